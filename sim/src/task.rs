//! The task types a frame is about (design: "Data"): the paper's situations,
//! decided for each ego state by [`crate::world::World::task_at`].

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};

/// What a frame is about, decided by [`crate::world::World::task_at`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Task {
    Turn,
    Obstacle,
    Straight,
}

impl Task {
    pub const ALL: [Task; 3] = [Task::Turn, Task::Obstacle, Task::Straight];

    pub fn as_str(self) -> &'static str {
        match self {
            Task::Turn => "turn",
            Task::Obstacle => "obstacle",
            Task::Straight => "straight",
        }
    }
}

impl fmt::Display for Task {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

/// Error parsing a [`Task`] name.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown task type {0:?} (expected turn, obstacle or straight)")]
pub struct UnknownTask(pub String);

impl FromStr for Task {
    type Err = UnknownTask;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        Task::ALL
            .into_iter()
            .find(|t| t.as_str() == s)
            .ok_or_else(|| UnknownTask(s.to_string()))
    }
}
