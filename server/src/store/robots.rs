//! Registered robots.

use super::{Store, now_s};
use crate::auth::RobotId;
use crate::error::Result;

impl Store {
    /// Stores a new robot with the hash of its token.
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

    /// The robot holding the token with this hash.
    pub async fn find_robot_by_token(&self, token_sha256: &[u8; 32]) -> Result<Option<RobotId>> {
        let id: Option<i64> = sqlx::query_scalar(r#"SELECT id FROM robots WHERE token_sha256 = ?"#)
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

    /// Every robot: (id, name, created_at).
    pub async fn list_robots(&self) -> Result<Vec<(i64, String, i64)>> {
        Ok(
            sqlx::query_as(r#"SELECT id, name, created_at FROM robots ORDER BY id"#)
                .fetch_all(&self.reader)
                .await?,
        )
    }
}
