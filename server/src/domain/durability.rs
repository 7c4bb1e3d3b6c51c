//! What an acknowledged write survives (docs/faults.md, "Durability"): the
//! store maps it to SQLite's `synchronous` on every connection.

/// What an acknowledged write survives: SQLite's `synchronous` setting in
/// WAL mode (docs/faults.md, "Durability").
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Durability {
    /// `synchronous = NORMAL`: the WAL is synced at checkpoints only, so a
    /// commit survives a crash of the process but a power loss or kernel
    /// crash may take the last commits before the next checkpoint (never
    /// corrupting the file).
    #[default]
    Normal,
    /// `synchronous = FULL`: the WAL is synced before every commit returns,
    /// so every commit the server has answered survives a power loss.
    Full,
}
