//! A server's database as a test reads it directly.

use sqlx::SqlitePool;

/// The schema's tables (not SQLite's own), by name.
pub async fn table_names(pool: &SqlitePool) -> Vec<String> {
    sqlx::query_scalar(
        "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' ORDER BY name",
    )
    .fetch_all(pool)
    .await
    .expect("tables")
}
