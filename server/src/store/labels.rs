//! Label answers: one row per frame a robot labelled, with its provenance.

use sqlx::Row;

use super::Store;
use crate::error::Result;

/// One stored label answer.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelRow {
    /// The LABEL item answered.
    pub work_id: i64,
    /// The robot that answered.
    pub robot_id: i64,
    /// Frame within the item's image set.
    pub frame_index: u32,
    /// Torque in [0, 1].
    pub torque: f32,
}

impl Store {
    /// Every label answer of a round, by item then frame.
    pub async fn round_labels(&self, round_id: i64) -> Result<Vec<LabelRow>> {
        let rows = sqlx::query(
            r#"SELECT work_id, robot_id, frame_index, torque FROM labels WHERE round_id = ?
               ORDER BY work_id, frame_index"#,
        )
        .bind(round_id)
        .fetch_all(&self.writer)
        .await?;
        Ok(rows
            .iter()
            .map(|row| LabelRow {
                work_id: row.get("work_id"),
                robot_id: row.get("robot_id"),
                frame_index: row.get::<i64, _>("frame_index") as u32,
                torque: row.get::<f64, _>("torque") as f32,
            })
            .collect())
    }
}
