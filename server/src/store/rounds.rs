//! Rounds, their transitions and participants.

use sqlx::Row;

use super::work::insert_work_items;
use super::{NewWorkItem, Page, Store, now_s};
use crate::crash_points::{self, CrashPoint};
use crate::domain::{RobotId, Stage};
use crate::error::Result;

/// A stored round.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RoundRow {
    /// Id.
    pub id: i64,
    /// `RoundStage` value.
    pub stage: i32,
    /// `RoundConfig` JSON.
    pub config_json: String,
    /// Why it failed.
    pub failure_reason: String,
    /// Creation, Unix seconds.
    pub created_at: i64,
    /// Last transition, Unix seconds.
    pub updated_at: i64,
}

/// A stored transition.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TransitionRow {
    /// Stage left.
    pub from_stage: i32,
    /// Stage entered.
    pub to_stage: i32,
    /// Why.
    pub reason: String,
    /// When, Unix seconds.
    pub at: i64,
}

fn round_row(row: &sqlx::sqlite::SqliteRow) -> RoundRow {
    RoundRow {
        id: row.get("id"),
        stage: row.get("stage"),
        config_json: row.get("config_json"),
        failure_reason: row.get("failure_reason"),
        created_at: row.get("created_at"),
        updated_at: row.get("updated_at"),
    }
}

impl Store {
    /// Creates a round in `stage` with its first history row.
    pub async fn insert_round(&self, stage: Stage, config_json: &str) -> Result<RoundRow> {
        let mut tx = self.writer.begin().await?;
        let now = now_s();
        let row = sqlx::query(
            r#"INSERT INTO rounds (stage, config_json, created_at, updated_at) VALUES (?, ?, ?, ?)
               RETURNING id, stage, config_json, failure_reason, created_at, updated_at"#,
        )
        .bind(stage)
        .bind(config_json)
        .bind(now)
        .bind(now)
        .fetch_one(&mut *tx)
        .await?;
        let round = round_row(&row);
        sqlx::query(r#"INSERT INTO round_transitions (round_id, from_stage, to_stage, reason, at) VALUES (?, 0, ?, 'started', ?)"#)
            .bind(round.id)
            .bind(stage)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(round)
    }

    /// A round by id.
    pub async fn get_round(&self, id: i64) -> Result<Option<RoundRow>> {
        let row = sqlx::query(r#"SELECT id, stage, config_json, failure_reason, created_at, updated_at FROM rounds WHERE id = ?"#)
            .bind(id)
            .fetch_optional(&self.reader)
            .await?;
        Ok(row.as_ref().map(round_row))
    }

    /// How many rounds each stage holds (stages without any left out).
    pub async fn rounds_by_stage(&self) -> Result<Vec<(Stage, i64)>> {
        Ok(
            sqlx::query_as("SELECT stage, count(*) FROM rounds GROUP BY stage")
                .fetch_all(&self.reader)
                .await?,
        )
    }

    /// A page of rounds, newest first.
    pub async fn list_rounds(&self, page: Page) -> Result<Vec<RoundRow>> {
        let rows = sqlx::query(
            r#"SELECT id, stage, config_json, failure_reason, created_at, updated_at FROM rounds
               WHERE (? IS NULL OR id < ?) ORDER BY id DESC LIMIT ?"#,
        )
        .bind(page.after)
        .bind(page.after)
        .bind(page.limit)
        .fetch_all(&self.reader)
        .await?;
        Ok(rows.iter().map(round_row).collect())
    }

    /// A round's transitions, oldest first.
    pub async fn round_history(&self, id: i64) -> Result<Vec<TransitionRow>> {
        let rows = sqlx::query(r#"SELECT from_stage, to_stage, reason, at FROM round_transitions WHERE round_id = ? ORDER BY id"#)
            .bind(id)
            .fetch_all(&self.reader)
            .await?;
        Ok(rows
            .iter()
            .map(|row| TransitionRow {
                from_stage: row.get("from_stage"),
                to_stage: row.get("to_stage"),
                reason: row.get("reason"),
                at: row.get("at"),
            })
            .collect())
    }

    /// Robots that joined a round, by id.
    pub async fn round_participants(&self, id: i64) -> Result<Vec<i64>> {
        Ok(sqlx::query_scalar(
            r#"SELECT robot_id FROM round_participants WHERE round_id = ? ORDER BY robot_id"#,
        )
        .bind(id)
        .fetch_all(&self.reader)
        .await?)
    }

    /// Whether a robot joined a round (one indexed lookup, whatever the
    /// fleet's size).
    pub async fn is_participant(&self, round_id: i64, robot: RobotId) -> Result<bool> {
        let found: Option<i64> = sqlx::query_scalar(
            r#"SELECT 1 FROM round_participants WHERE round_id = ? AND robot_id = ?"#,
        )
        .bind(round_id)
        .bind(robot.0)
        .fetch_optional(&self.reader)
        .await?;
        Ok(found.is_some())
    }

    /// Rounds a robot joined, newest first.
    pub async fn rounds_of_robot(&self, robot: RobotId) -> Result<Vec<i64>> {
        Ok(sqlx::query_scalar(
            r#"SELECT round_id FROM round_participants WHERE robot_id = ? ORDER BY round_id DESC"#,
        )
        .bind(robot.0)
        .fetch_all(&self.reader)
        .await?)
    }

    /// Adds a robot to a round while it is in `open_stage`; false when the
    /// round is not in that stage (the check and the insert are one statement).
    pub async fn join_round(
        &self,
        round_id: i64,
        robot: RobotId,
        open_stage: Stage,
    ) -> Result<bool> {
        sqlx::query(
            r#"INSERT INTO round_participants (round_id, robot_id, joined_at)
               SELECT id, ?, ? FROM rounds WHERE id = ? AND stage = ?
               ON CONFLICT DO NOTHING"#,
        )
        .bind(robot.0)
        .bind(now_s())
        .bind(round_id)
        .bind(open_stage)
        .execute(&self.writer)
        .await?;
        let joined: Option<i64> = sqlx::query_scalar(
            r#"SELECT 1 FROM round_participants WHERE round_id = ? AND robot_id = ?"#,
        )
        .bind(round_id)
        .bind(robot.0)
        .fetch_optional(&self.writer)
        .await?;
        Ok(joined.is_some())
    }

    /// Moves a round from `from` to `to` and queues `work`, all in one
    /// transaction; false (and nothing written) when the round is no longer
    /// in `from`.
    pub async fn transition_round(
        &self,
        round_id: i64,
        from: Stage,
        to: Stage,
        reason: &str,
        failure_reason: &str,
        work: &[NewWorkItem],
    ) -> Result<bool> {
        let mut tx = self.writer.begin().await?;
        let now = now_s();
        let moved = sqlx::query(
            r#"UPDATE rounds SET stage = ?, failure_reason = ?, updated_at = ? WHERE id = ? AND stage = ?"#,
        )
        .bind(to)
        .bind(failure_reason)
        .bind(now)
        .bind(round_id)
        .bind(from)
        .execute(&mut *tx)
        .await?;
        if moved.rows_affected() != 1 {
            return Ok(false);
        }
        sqlx::query(r#"INSERT INTO round_transitions (round_id, from_stage, to_stage, reason, at) VALUES (?, ?, ?, ?, ?)"#)
            .bind(round_id)
            .bind(from)
            .bind(to)
            .bind(reason)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        insert_work_items(&mut tx, round_id, work).await?;
        crash_points::reached(CrashPoint::RoundTransition);
        tx.commit().await?;
        Ok(true)
    }

    /// Rounds not yet CLOSED or FAILED, by id.
    pub async fn live_rounds(&self) -> Result<Vec<i64>> {
        Ok(
            sqlx::query_scalar(r#"SELECT id FROM rounds WHERE stage NOT IN (?, ?) ORDER BY id"#)
                .bind(Stage::Closed)
                .bind(Stage::Failed)
                .fetch_all(&self.writer)
                .await?,
        )
    }
}
