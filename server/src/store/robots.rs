//! Registered robots: registration (static or limited enrollment key),
//! token lookup and revocation.

use sqlx::Row;

use super::{Page, Store, now_s};
use crate::domain::RobotId;
use crate::error::Result;

/// A registered robot as the operator sees it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RobotRow {
    /// Id.
    pub id: i64,
    /// Name.
    pub name: String,
    /// Registration time, Unix seconds.
    pub created_at: i64,
    /// Revocation time, Unix seconds.
    pub revoked_at: Option<i64>,
    /// The enrollment key that admitted it; `None` = the static key.
    pub enrollment_key_id: Option<i64>,
}

/// An enrollment key that admits one more robot now; binds its SHA-256,
/// then the time (seconds).
const USABLE_KEY: &str = "key_sha256 = ? AND uses < max_uses AND revoked_at IS NULL \
     AND (expires_at IS NULL OR expires_at > ?)";

const ROBOT_COLUMNS: &str = "id, name, created_at, revoked_at, enrollment_key_id";

fn robot_row(row: &sqlx::sqlite::SqliteRow) -> RobotRow {
    RobotRow {
        id: row.get("id"),
        name: row.get("name"),
        created_at: row.get("created_at"),
        revoked_at: row.get("revoked_at"),
        enrollment_key_id: row.get("enrollment_key_id"),
    }
}

/// What revoking a robot changed.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Revocation {
    /// The robot after revocation.
    pub robot: RobotRow,
    /// Leased work items given back.
    pub released_leases: u64,
}

impl Store {
    /// Stores a new robot with the hash of its token (admitted by the
    /// static enrollment key).
    pub async fn insert_robot(&self, name: &str, token_sha256: &[u8; 32]) -> Result<RobotId> {
        let id: i64 = sqlx::query_scalar(
            r#"INSERT INTO robots (name, token_sha256, created_at) VALUES (?, ?, ?) RETURNING id"#,
        )
        .bind(name)
        .bind(&token_sha256[..])
        .bind(now_s())
        .fetch_one(&self.writer)
        .await?;
        Ok(RobotId(id))
    }

    /// Consumes one use of a live enrollment key and stores the robot, in one
    /// transaction: `None` (and nothing changed) when no key with this hash
    /// has a use left, is unexpired and unrevoked.
    pub async fn insert_robot_with_key(
        &self,
        key_sha256: &[u8; 32],
        name: &str,
        token_sha256: &[u8; 32],
    ) -> Result<Option<RobotId>> {
        let now = now_s();
        // A wrong key is answered from a reader: an unauthenticated caller
        // must not queue on the single writer. The update below checks again,
        // in the transaction that spends the use.
        let usable: Option<i64> = sqlx::query_scalar(&format!(
            "SELECT 1 FROM enrollment_keys WHERE {USABLE_KEY} LIMIT 1"
        ))
        .bind(&key_sha256[..])
        .bind(now)
        .fetch_optional(&self.reader)
        .await?;
        if usable.is_none() {
            return Ok(None);
        }
        let mut tx = self.writer.begin().await?;
        let key_id: Option<i64> = sqlx::query_scalar(&format!(
            "UPDATE enrollment_keys SET uses = uses + 1 WHERE {USABLE_KEY} RETURNING id"
        ))
        .bind(&key_sha256[..])
        .bind(now)
        .fetch_optional(&mut *tx)
        .await?;
        let Some(key_id) = key_id else {
            tx.rollback().await?;
            return Ok(None);
        };
        let id: i64 = sqlx::query_scalar(
            r#"INSERT INTO robots (name, token_sha256, created_at, enrollment_key_id)
               VALUES (?, ?, ?, ?) RETURNING id"#,
        )
        .bind(name)
        .bind(&token_sha256[..])
        .bind(now)
        .bind(key_id)
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(Some(RobotId(id)))
    }

    /// The unrevoked robot holding the token with this hash.
    pub async fn find_robot_by_token(&self, token_sha256: &[u8; 32]) -> Result<Option<RobotId>> {
        let id: Option<i64> = sqlx::query_scalar(
            r#"SELECT id FROM robots WHERE token_sha256 = ? AND revoked_at IS NULL"#,
        )
        .bind(&token_sha256[..])
        .fetch_optional(&self.reader)
        .await?;
        Ok(id.map(RobotId))
    }

    /// A robot's name.
    pub async fn robot_name(&self, robot: RobotId) -> Result<Option<String>> {
        Ok(
            sqlx::query_scalar(r#"SELECT name FROM robots WHERE id = ?"#)
                .bind(robot.0)
                .fetch_optional(&self.reader)
                .await?,
        )
    }

    /// One robot.
    pub async fn get_robot(&self, id: i64) -> Result<Option<RobotRow>> {
        let row = sqlx::query(&format!("SELECT {ROBOT_COLUMNS} FROM robots WHERE id = ?"))
            .bind(id)
            .fetch_optional(&self.writer)
            .await?;
        Ok(row.as_ref().map(robot_row))
    }

    /// A page of robots, by id.
    pub async fn list_robots(&self, page: Page) -> Result<Vec<RobotRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {ROBOT_COLUMNS} FROM robots WHERE (? IS NULL OR id > ?) ORDER BY id LIMIT ?"
        ))
        .bind(page.after)
        .bind(page.after)
        .bind(page.limit)
        .fetch_all(&self.reader)
        .await?;
        Ok(rows.iter().map(robot_row).collect())
    }

    /// Revokes a robot's token and gives back the work items it holds, in one
    /// transaction. `None` for an unknown robot; a robot already revoked
    /// keeps its first revocation (and releases nothing more).
    pub async fn revoke_robot(&self, id: i64, reason: &str) -> Result<Option<Revocation>> {
        let now = now_s();
        let mut tx = self.writer.begin().await?;
        let newly = sqlx::query(
            r#"UPDATE robots SET revoked_at = ?, revoked_reason = ? WHERE id = ? AND revoked_at IS NULL"#,
        )
        .bind(now)
        .bind(reason)
        .bind(id)
        .execute(&mut *tx)
        .await?
        .rows_affected()
            == 1;
        let released = if newly {
            sqlx::query(
                r#"UPDATE work_items SET state = 'pending', lease_owner = NULL, lease_expires_at = NULL,
                          updated_at = ?
                   WHERE state = 'leased' AND lease_owner = ?"#,
            )
            .bind(now)
            .bind(id)
            .execute(&mut *tx)
            .await?
            .rows_affected()
        } else {
            0
        };
        let row = sqlx::query(&format!("SELECT {ROBOT_COLUMNS} FROM robots WHERE id = ?"))
            .bind(id)
            .fetch_optional(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(row.as_ref().map(|row| Revocation {
            robot: robot_row(row),
            released_leases: released,
        }))
    }
}

#[cfg(test)]
mod tests {
    use std::time::Duration;

    use super::*;

    /// While the writer is held (a long upload commit, say), a Register
    /// with a wrong key is still answered at once, and a right one waits for
    /// the writer and then enrols.
    #[tokio::test]
    async fn a_wrong_enrollment_key_never_waits_for_the_writer() {
        let dir = tempfile::tempdir().expect("dir");
        let store = Store::open(&dir.path().join("db"), 1).await.expect("open");
        let key = [7u8; 32];
        store
            .insert_enrollment_key(&key, "fleet", 1, None)
            .await
            .expect("key");
        let held = store.writer.begin().await.expect("hold the writer");
        let wrong = tokio::time::timeout(
            Duration::from_secs(2),
            store.insert_robot_with_key(&[8u8; 32], "mallory", &[1u8; 32]),
        )
        .await
        .expect("answered without the writer")
        .expect("query");
        assert_eq!(wrong, None);
        let right = tokio::spawn({
            let store = store.clone();
            async move { store.insert_robot_with_key(&key, "alice", &[2u8; 32]).await }
        });
        tokio::time::sleep(Duration::from_millis(100)).await;
        assert!(
            !right.is_finished(),
            "a right key spends its use on the writer"
        );
        held.rollback().await.expect("release");
        let robot = right.await.expect("task").expect("query");
        assert!(robot.is_some(), "enrolled once the writer was free");
        // The key is used up now: refused from the reader too.
        let again = store
            .insert_robot_with_key(&key, "bob", &[3u8; 32])
            .await
            .expect("query");
        assert_eq!(again, None);
    }
}
