//! Enrollment keys created by the operator: limited in uses, optionally in
//! time, revocable. Only their SHA-256 is stored.

use sqlx::Row;

use super::{Page, Store, now_s};
use crate::error::Result;

/// A stored enrollment key (never the key itself).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EnrollmentKeyRow {
    /// Id.
    pub id: i64,
    /// Operator's label.
    pub label: String,
    /// Registrations it admits.
    pub max_uses: i64,
    /// Registrations admitted so far.
    pub uses: i64,
    /// Expiry, Unix seconds.
    pub expires_at: Option<i64>,
    /// Revocation time, Unix seconds.
    pub revoked_at: Option<i64>,
    /// Creation time, Unix seconds.
    pub created_at: i64,
}

const KEY_COLUMNS: &str = "id, label, max_uses, uses, expires_at, revoked_at, created_at";

fn key_row(row: &sqlx::sqlite::SqliteRow) -> EnrollmentKeyRow {
    EnrollmentKeyRow {
        id: row.get("id"),
        label: row.get("label"),
        max_uses: row.get("max_uses"),
        uses: row.get("uses"),
        expires_at: row.get("expires_at"),
        revoked_at: row.get("revoked_at"),
        created_at: row.get("created_at"),
    }
}

impl Store {
    /// Stores a new key by its hash.
    pub async fn insert_enrollment_key(
        &self,
        key_sha256: &[u8; 32],
        label: &str,
        max_uses: u32,
        expires_at: Option<i64>,
    ) -> Result<EnrollmentKeyRow> {
        let row = sqlx::query(&format!(
            r#"INSERT INTO enrollment_keys (key_sha256, label, max_uses, expires_at, created_at)
               VALUES (?, ?, ?, ?, ?) RETURNING {KEY_COLUMNS}"#
        ))
        .bind(&key_sha256[..])
        .bind(label)
        .bind(max_uses)
        .bind(expires_at)
        .bind(now_s())
        .fetch_one(&self.writer)
        .await?;
        Ok(key_row(&row))
    }

    /// A page of keys, by id.
    pub async fn list_enrollment_keys(&self, page: Page) -> Result<Vec<EnrollmentKeyRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {KEY_COLUMNS} FROM enrollment_keys WHERE (? IS NULL OR id > ?) ORDER BY id LIMIT ?"
        ))
        .bind(page.after)
        .bind(page.after)
        .bind(page.limit)
        .fetch_all(&self.reader)
        .await?;
        Ok(rows.iter().map(key_row).collect())
    }

    /// Revokes a key (a revoked key keeps its first revocation time); `None`
    /// when unknown.
    pub async fn revoke_enrollment_key(&self, id: i64) -> Result<Option<EnrollmentKeyRow>> {
        let row = sqlx::query(&format!(
            r#"UPDATE enrollment_keys SET revoked_at = coalesce(revoked_at, ?) WHERE id = ?
               RETURNING {KEY_COLUMNS}"#
        ))
        .bind(now_s())
        .bind(id)
        .fetch_optional(&self.writer)
        .await?;
        Ok(row.as_ref().map(key_row))
    }
}
