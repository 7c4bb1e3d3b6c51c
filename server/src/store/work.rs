//! Work items and their leases, coordinated in the database (row leases, not
//! in-memory locks) so a restart or a second replica never hands one item
//! to two robots at once.

use sqlx::{Sqlite, Transaction};

use super::{Page, Store, now_ms, now_s};
use crate::domain::{RobotId, Stage, WorkKind, WorkState};
use crate::error::{Error, Result};

/// A work item to queue.
#[derive(Debug, Clone, PartialEq)]
pub struct NewWorkItem {
    /// Stage it belongs to: offered only while the round is in it.
    pub stage: Stage,
    /// What the robot is asked to do.
    pub kind: WorkKind,
    /// Addressee; `None` = any participant.
    pub robot_id: Option<i64>,
    /// Generator sub-round.
    pub sub_round: u32,
    /// Artifacts read (lowercase hex SHA-256).
    pub inputs: Vec<String>,
    /// Parameters, JSON object.
    pub params_json: String,
    /// Leases before it fails.
    pub max_attempts: u32,
    /// Lease length, milliseconds.
    pub lease_ms: i64,
}

/// A stored work item, the one row struct of `work_items` (read by column
/// name, `WORK_COLUMNS`).
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct WorkRow {
    /// Id.
    pub id: i64,
    /// Round.
    pub round_id: i64,
    /// Stage it belongs to: offered only while the round is in it.
    pub stage: Stage,
    /// What the robot is asked to do.
    pub kind: WorkKind,
    /// Addressee; `None` = any participant.
    pub robot_id: Option<i64>,
    /// Generator sub-round.
    pub sub_round: i64,
    /// Inputs, JSON array of SHA-256.
    pub inputs_json: String,
    /// Parameters JSON.
    pub params_json: String,
    /// Where it is in its life.
    pub state: WorkState,
    /// Lease holder (the robot that completed it, once done).
    pub lease_owner: Option<i64>,
    /// Lease end, Unix ms.
    pub lease_expires_at: Option<i64>,
    /// Leases so far.
    pub attempts: i64,
    /// Outputs, JSON array of SHA-256.
    pub outputs_json: String,
    /// Result JSON object.
    pub result_json: String,
    /// Why it failed.
    pub failure_reason: String,
}

const WORK_COLUMNS: &str = "id, round_id, stage, kind, robot_id, sub_round, inputs_json, params_json, state, lease_owner, lease_expires_at, attempts, outputs_json, result_json, failure_reason";

/// Inserts items (and their input rows) inside a caller's transaction.
pub(super) async fn insert_work_items(
    tx: &mut Transaction<'_, Sqlite>,
    round_id: i64,
    items: &[NewWorkItem],
) -> Result<Vec<i64>> {
    let now = now_s();
    let mut ids = Vec::with_capacity(items.len());
    for item in items {
        let inputs_json =
            serde_json::to_string(&item.inputs).map_err(|e| Error::Internal(e.to_string()))?;
        let id: i64 = sqlx::query_scalar(
            r#"INSERT INTO work_items (round_id, stage, kind, robot_id, sub_round, inputs_json, params_json, state,
                                       max_attempts, lease_ms, created_at, updated_at)
               VALUES (?, ?, ?, ?, ?, ?, ?, 'pending', ?, ?, ?, ?) RETURNING id"#,
        )
        .bind(round_id)
        .bind(item.stage)
        .bind(item.kind)
        .bind(item.robot_id)
        .bind(item.sub_round)
        .bind(inputs_json)
        .bind(&item.params_json)
        .bind(item.max_attempts)
        .bind(item.lease_ms)
        .bind(now)
        .bind(now)
        .fetch_one(&mut **tx)
        .await?;
        for sha in &item.inputs {
            sqlx::query(
                r#"INSERT INTO work_inputs (work_id, sha256) VALUES (?, ?) ON CONFLICT DO NOTHING"#,
            )
            .bind(id)
            .bind(sha)
            .execute(&mut **tx)
            .await?;
        }
        ids.push(id);
    }
    Ok(ids)
}

/// The items robot `?1` may be offered, as `FROM … WHERE …`: of the stage
/// their round is in, in a round it joined, addressed to it or to any
/// participant; `round` names the round's parameter (0: every round).
fn robot_work(round: &str) -> String {
    format!(
        r#"FROM work_items w
           JOIN rounds r ON r.id = w.round_id
           JOIN round_participants p ON p.round_id = w.round_id AND p.robot_id = ?1
           WHERE w.stage = r.stage
             AND (w.robot_id IS NULL OR w.robot_id = ?1)
             AND ({round} = 0 OR w.round_id = {round})"#
    )
}

/// An item that can be leased at time `?2` (Unix ms): pending, or leased
/// with a lease that ran out.
const TAKEABLE: &str = "(w.state = 'pending' OR (w.state = 'leased' AND w.lease_expires_at < ?2))";

impl Store {
    /// Queues one work item.
    pub async fn insert_work_item(&self, round_id: i64, item: &NewWorkItem) -> Result<WorkRow> {
        let mut tx = self.writer.begin().await?;
        let ids = insert_work_items(&mut tx, round_id, std::slice::from_ref(item)).await?;
        tx.commit().await?;
        let id = ids
            .first()
            .copied()
            .ok_or_else(|| Error::Internal("no work item id".into()))?;
        self.get_work(id)
            .await?
            .ok_or_else(|| Error::Internal(format!("work item {id} vanished")))
    }

    /// A work item by id.
    pub async fn get_work(&self, id: i64) -> Result<Option<WorkRow>> {
        let row = sqlx::query_as::<_, WorkRow>(&format!(
            "SELECT {WORK_COLUMNS} FROM work_items WHERE id = ?"
        ))
        .bind(id)
        .fetch_optional(&self.writer)
        .await?;
        Ok(row)
    }

    /// Work items whose lease runs at `now_ms` (a lapsed lease is offered
    /// again, so it is not counted).
    pub async fn live_leases(&self, now_ms: i64) -> Result<i64> {
        Ok(sqlx::query_scalar(
            "SELECT count(*) FROM work_items WHERE state = 'leased' AND lease_expires_at >= ?",
        )
        .bind(now_ms)
        .fetch_one(&self.reader)
        .await?)
    }

    /// A page of a round's items, oldest first.
    pub async fn list_work(&self, round_id: i64, page: Page) -> Result<Vec<WorkRow>> {
        let rows = sqlx::query_as::<_, WorkRow>(&format!(
            "SELECT {WORK_COLUMNS} FROM work_items WHERE round_id = ? AND (? IS NULL OR id > ?)
             ORDER BY id LIMIT ?"
        ))
        .bind(round_id)
        .bind(page.after)
        .bind(page.after)
        .bind(page.limit)
        .fetch_all(&self.reader)
        .await?;
        Ok(rows)
    }

    /// Whether [`Self::lease_next_work`] could lease the robot anything now,
    /// asked on a read connection: an idle robot's `Subscribe` stream wakes
    /// on each change, and each look is then a read, in parallel, not a turn
    /// of the one writer.
    pub async fn has_offerable_work(&self, robot: RobotId, round_id: i64) -> Result<bool> {
        let found: Option<i64> = sqlx::query_scalar(&format!(
            "SELECT 1 {} AND {TAKEABLE} LIMIT 1",
            robot_work("?3")
        ))
        .bind(robot.0)
        .bind(now_ms())
        .bind(round_id)
        .fetch_optional(&self.reader)
        .await?;
        Ok(found.is_some())
    }

    /// When the first lease the robot could take over runs out, Unix ms: the
    /// earliest expiry among leased items it may be offered (`round_id` 0:
    /// every round it joined). `None` when no such lease is held: then only
    /// a change (`ServerState::work_changed`) can bring it work.
    pub async fn next_lease_expiry(&self, robot: RobotId, round_id: i64) -> Result<Option<i64>> {
        let at: Option<i64> = sqlx::query_scalar(&format!(
            "SELECT MIN(w.lease_expires_at) {} AND w.state = 'leased'",
            robot_work("?2")
        ))
        .bind(robot.0)
        .bind(round_id)
        .fetch_one(&self.reader)
        .await?;
        Ok(at)
    }

    /// Leases the oldest item the robot may take now: pending, or leased with
    /// an expired lease, of the stage its round is in, addressed to the robot
    /// or to any participant, unless the robot is revoked. Items whose
    /// expired lease was their last attempt are failed first.
    pub async fn lease_next_work(&self, robot: RobotId, round_id: i64) -> Result<Option<WorkRow>> {
        let now = now_ms();
        let mut tx = self.writer.begin().await?;
        sqlx::query(
            r#"UPDATE work_items SET state = 'failed', failure_reason = 'lease expired on the last attempt', updated_at = ?1
               WHERE state = 'leased' AND lease_expires_at < ?2 AND attempts >= max_attempts"#,
        )
        .bind(now / 1000)
        .bind(now)
        .execute(&mut *tx)
        .await?;
        let row = sqlx::query_as::<_, WorkRow>(&format!(
            r#"UPDATE work_items
               SET state = 'leased', lease_owner = ?1, lease_expires_at = ?2 + lease_ms, attempts = attempts + 1,
                   updated_at = ?3
               WHERE id = (
                   SELECT w.id {items}
                     AND {TAKEABLE}
                     AND EXISTS (SELECT 1 FROM robots b WHERE b.id = ?1 AND b.revoked_at IS NULL)
                   ORDER BY w.id LIMIT 1)
               RETURNING {WORK_COLUMNS}"#,
            items = robot_work("?4"),
        ))
        .bind(robot.0)
        .bind(now)
        .bind(now / 1000)
        .bind(round_id)
        .fetch_optional(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(row)
    }

    /// Marks an item the robot holds as done with its outputs; false when
    /// the robot does not hold its lease (expired and re-leased, or never).
    pub async fn complete_work(
        &self,
        robot: RobotId,
        id: i64,
        outputs_json: &str,
        result_json: &str,
    ) -> Result<bool> {
        let done = sqlx::query(
            r#"UPDATE work_items SET state = 'done', outputs_json = ?, result_json = ?, updated_at = ?
               WHERE id = ? AND state = 'leased' AND lease_owner = ?"#,
        )
        .bind(outputs_json)
        .bind(result_json)
        .bind(now_s())
        .bind(id)
        .bind(robot.0)
        .execute(&self.writer)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Gives an item back: pending again, or failed when `permanent` or out
    /// of attempts; false when the robot does not hold its lease.
    pub async fn fail_work(
        &self,
        robot: RobotId,
        id: i64,
        reason: &str,
        permanent: bool,
    ) -> Result<bool> {
        let failed = sqlx::query(
            r#"UPDATE work_items
               SET state = CASE WHEN ? OR attempts >= max_attempts THEN 'failed' ELSE 'pending' END,
                   failure_reason = ?, lease_owner = NULL, lease_expires_at = NULL, updated_at = ?
               WHERE id = ? AND state = 'leased' AND lease_owner = ?"#,
        )
        .bind(permanent)
        .bind(reason)
        .bind(now_s())
        .bind(id)
        .bind(robot.0)
        .execute(&self.writer)
        .await?;
        Ok(failed.rows_affected() == 1)
    }

    /// Stores a labelling task's answers with provenance and completes the
    /// task, in one transaction; false when the robot does not hold its lease.
    pub async fn submit_labels(
        &self,
        robot: RobotId,
        work: &WorkRow,
        image_set: &str,
        labels: &[(u32, f32)],
    ) -> Result<bool> {
        let mut tx = self.writer.begin().await?;
        let now = now_s();
        let done = sqlx::query(
            r#"UPDATE work_items SET state = 'done', result_json = ?, updated_at = ?
               WHERE id = ? AND state = 'leased' AND lease_owner = ?"#,
        )
        .bind(format!(r#"{{"labels": {}}}"#, labels.len()))
        .bind(now)
        .bind(work.id)
        .bind(robot.0)
        .execute(&mut *tx)
        .await?;
        if done.rows_affected() != 1 {
            return Ok(false);
        }
        for (frame, torque) in labels {
            sqlx::query(
                r#"INSERT INTO labels (work_id, round_id, robot_id, image_set, frame_index, torque, created_at)
                   VALUES (?, ?, ?, ?, ?, ?, ?)"#,
            )
            .bind(work.id)
            .bind(work.round_id)
            .bind(robot.0)
            .bind(image_set)
            .bind(frame)
            .bind(f64::from(*torque))
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        tx.commit().await?;
        Ok(true)
    }

    /// A round's work items with results, oldest first (read on the writer,
    /// so a completion the coordinator was just woken for is seen).
    pub async fn round_work(&self, round_id: i64) -> Result<Vec<WorkRow>> {
        let rows = sqlx::query_as::<_, WorkRow>(&format!(
            "SELECT {WORK_COLUMNS} FROM work_items WHERE round_id = ? ORDER BY id"
        ))
        .bind(round_id)
        .fetch_all(&self.writer)
        .await?;
        Ok(rows)
    }

    /// Fails every item whose lease expired on its last attempt (what
    /// leasing does lazily), so the coordinator sees such items as failed
    /// even when no robot asks for work any more.
    pub async fn fail_exhausted_leases(&self) -> Result<u64> {
        let now = now_ms();
        let done = sqlx::query(
            r#"UPDATE work_items SET state = 'failed', failure_reason = 'lease expired on the last attempt', updated_at = ?1
               WHERE state = 'leased' AND lease_expires_at < ?2 AND attempts >= max_attempts"#,
        )
        .bind(now / 1000)
        .bind(now)
        .execute(&self.writer)
        .await?;
        Ok(done.rows_affected())
    }

    /// Fails the items of a round's current stage that nobody answered in
    /// time (docs/round.md, "Deadlines"): leased, and `timeout_ms` past the
    /// lease's end; or pending, and `timeout_ms` past one lease length after
    /// it was queued or last given back. The reason names the robot that
    /// held or was to take the item. Returns how many were failed.
    pub async fn fail_overdue_work(&self, round_id: i64, timeout_ms: i64) -> Result<u64> {
        let now = now_ms();
        let timeout_s = timeout_ms / 1000;
        let done = sqlx::query(
            r#"UPDATE work_items
               SET failure_reason = CASE
                       WHEN state = 'leased' THEN 'robot ' || lease_owner || ' went silent: no answer '
                            || ?4 || ' s (robot_timeout_s) after its lease ended'
                       WHEN robot_id IS NOT NULL THEN 'robot ' || robot_id || ' never came for it: not leased '
                            || ?4 || ' s (robot_timeout_s) after one lease length'
                       ELSE 'no participant took it within ' || ?4 || ' s (robot_timeout_s) after one lease length'
                   END,
                   state = 'failed', updated_at = ?5
               WHERE round_id = ?1
                 AND stage = (SELECT stage FROM rounds WHERE id = ?1)
                 AND ((state = 'leased' AND lease_expires_at + ?2 < ?3)
                      OR (state = 'pending' AND updated_at * 1000 + lease_ms + ?2 < ?3))"#,
        )
        .bind(round_id)
        .bind(timeout_ms)
        .bind(now)
        .bind(timeout_s)
        .bind(now / 1000)
        .execute(&self.writer)
        .await?;
        Ok(done.rows_affected())
    }

    /// Offers a round's unanswered items of `kind` to any participant: those
    /// leased past their lease end, and those never leased within one lease
    /// length of being queued (their addressee is gone). Returns how many.
    pub async fn release_unanswered(&self, round_id: i64, kind: WorkKind) -> Result<u64> {
        let now = now_ms();
        let done = sqlx::query(
            r#"UPDATE work_items SET robot_id = NULL, updated_at = ?1
               WHERE round_id = ?2 AND kind = ?3 AND robot_id IS NOT NULL
                 AND ((state = 'leased' AND lease_expires_at < ?4)
                      OR (state = 'pending' AND created_at * 1000 + lease_ms < ?4))"#,
        )
        .bind(now / 1000)
        .bind(round_id)
        .bind(kind)
        .bind(now)
        .execute(&self.writer)
        .await?;
        Ok(done.rows_affected())
    }

    /// Queues items of one generator sub-round while the round is in
    /// `stage`, in one transaction; false (nothing written) when the round
    /// left `stage` or items of that kind and sub-round already exist, so a
    /// redone step never queues a sub-round twice.
    pub async fn queue_sub_round(
        &self,
        round_id: i64,
        stage: Stage,
        kind: WorkKind,
        sub_round: u32,
        items: &[NewWorkItem],
    ) -> Result<bool> {
        let mut tx = self.writer.begin().await?;
        let in_stage: Option<i64> =
            sqlx::query_scalar(r#"SELECT 1 FROM rounds WHERE id = ? AND stage = ?"#)
                .bind(round_id)
                .bind(stage)
                .fetch_optional(&mut *tx)
                .await?;
        let existing: i64 = sqlx::query_scalar(
            r#"SELECT count(*) FROM work_items WHERE round_id = ? AND kind = ? AND sub_round = ?"#,
        )
        .bind(round_id)
        .bind(kind)
        .bind(sub_round)
        .fetch_one(&mut *tx)
        .await?;
        if in_stage.is_none() || existing > 0 {
            return Ok(false);
        }
        insert_work_items(&mut tx, round_id, items).await?;
        tx.commit().await?;
        Ok(true)
    }
}
