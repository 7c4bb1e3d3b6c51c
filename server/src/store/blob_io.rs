//! SQLite incremental blob I/O for chunk rows, on a connection locked out
//! of its sqlx worker.
//!
//! Through sqlx a 1 MiB chunk is copied several times on its way in (the
//! bound parameter, then the record SQLite builds from it, then its pages)
//! and out (SQLite assembling the column, the row's copy of the value, the
//! `Vec` taken from the row), each copy into a freshly mapped buffer. Blob
//! I/O copies straight between the caller's buffer and the pages: a chunk
//! is inserted as a `zeroblob` of its length and filled with
//! [`write_blob`] in the same transaction (so no committed row ever holds
//! the zeros), and read with one [`read_blob`] into the buffer that is sent.
//!
//! A run of chunks is staged by [`stage_run`] in one go: its transaction,
//! inserts, blob writes and the upload's new count all run through SQLite's
//! C API on the caller's thread. Through sqlx every statement is a round
//! trip to the connection's worker thread, and with eight uploads on two
//! cores each trip waits to be scheduled: the single writer sat idle, holding
//! the connection, for about half of its time (measured: writer thread 46 %
//! busy, 20 % of both cores idle, while eight robots' uploads waited for it).
//!
//! The calls run on the calling thread while the connection's worker waits.

use std::borrow::Cow;
use std::ffi::{CStr, c_int, c_void};
use std::ptr::NonNull;

use libsqlite3_sys as ffi;
use sqlx::error::{DatabaseError, ErrorKind};
use sqlx::sqlite::LockedSqliteHandle;

use crate::crash_points::{self, CrashPoint};

/// A failed call through SQLite's C API on the locked connection, with
/// SQLite's extended result code (so storage faults such as `SQLITE_FULL`
/// map to the same statuses as elsewhere).
#[derive(Debug, thiserror::Error)]
#[error("{message} (SQLite code {code})")]
pub struct CallError {
    code: c_int,
    message: String,
}

impl CallError {
    /// The connection's last error, or `fallback` when SQLite recorded none.
    fn last(db: NonNull<ffi::sqlite3>, fallback: c_int) -> sqlx::Error {
        // SAFETY: `db` is an open connection the caller holds locked;
        // sqlite3_errmsg returns a NUL-terminated string owned by it, copied
        // here before any other call on the connection.
        let (code, message) = unsafe {
            let code = ffi::sqlite3_extended_errcode(db.as_ptr());
            let msg = ffi::sqlite3_errmsg(db.as_ptr());
            let message = if msg.is_null() {
                String::from("unknown SQLite error")
            } else {
                CStr::from_ptr(msg).to_string_lossy().into_owned()
            };
            (code, message)
        };
        let code = if code == ffi::SQLITE_OK {
            fallback
        } else {
            code
        };
        sqlx::Error::Database(Box::new(Self { code, message }))
    }
}

impl DatabaseError for CallError {
    fn message(&self) -> &str {
        &self.message
    }

    fn code(&self) -> Option<Cow<'_, str>> {
        Some(Cow::Owned(self.code.to_string()))
    }

    fn as_error(&self) -> &(dyn std::error::Error + Send + Sync + 'static) {
        self
    }

    fn as_error_mut(&mut self) -> &mut (dyn std::error::Error + Send + Sync + 'static) {
        self
    }

    fn into_error(self: Box<Self>) -> Box<dyn std::error::Error + Send + Sync + 'static> {
        self
    }

    fn kind(&self) -> ErrorKind {
        ErrorKind::Other
    }
}

/// An open blob handle, closed on drop.
struct Blob {
    blob: NonNull<ffi::sqlite3_blob>,
}

impl Blob {
    /// Opens column `data` of row `rowid` of `upload_chunks`, for writing
    /// when `write`.
    fn open(db: NonNull<ffi::sqlite3>, rowid: i64, write: bool) -> Result<Self, sqlx::Error> {
        let mut blob = std::ptr::null_mut();
        // SAFETY: `db` is open and locked by the caller; the names are
        // NUL-terminated literals; `blob` receives the handle.
        let rc = unsafe {
            ffi::sqlite3_blob_open(
                db.as_ptr(),
                c"main".as_ptr(),
                c"upload_chunks".as_ptr(),
                c"data".as_ptr(),
                rowid,
                c_int::from(write),
                &raw mut blob,
            )
        };
        match NonNull::new(blob) {
            Some(blob) if rc == ffi::SQLITE_OK => Ok(Self { blob }),
            // On failure SQLite may still hand back a handle to close.
            Some(blob) => {
                let error = CallError::last(db, rc);
                drop(Self { blob });
                Err(error)
            }
            None => Err(CallError::last(db, rc)),
        }
    }

    fn len(&self) -> usize {
        // SAFETY: the handle is open.
        let n = unsafe { ffi::sqlite3_blob_bytes(self.blob.as_ptr()) };
        usize::try_from(n).unwrap_or(0)
    }
}

impl Drop for Blob {
    fn drop(&mut self) {
        // SAFETY: the handle is open and closed exactly once, here.
        unsafe {
            ffi::sqlite3_blob_close(self.blob.as_ptr());
        }
    }
}

/// Reads the whole `data` blob of chunk row `rowid` into a new buffer of
/// exactly its length.
pub fn read_blob(handle: &mut LockedSqliteHandle<'_>, rowid: i64) -> Result<Vec<u8>, sqlx::Error> {
    let db = handle.as_raw_handle();
    let blob = Blob::open(db, rowid, false)?;
    let len = blob.len();
    let n = c_int::try_from(len)
        .map_err(|_| sqlx::Error::Protocol(format!("chunk row {rowid}: blob of {len} bytes")))?;
    let mut buf: Vec<u8> = Vec::with_capacity(len);
    // SAFETY: `buf` has room for `len` bytes; sqlite3_blob_read fills all
    // `n` = `len` of them or fails, and only on success is the length set.
    let rc = unsafe {
        ffi::sqlite3_blob_read(blob.blob.as_ptr(), buf.as_mut_ptr().cast::<c_void>(), n, 0)
    };
    if rc != ffi::SQLITE_OK {
        return Err(CallError::last(db, rc));
    }
    // SAFETY: the read above initialised all `len` bytes.
    unsafe { buf.set_len(len) };
    Ok(buf)
}

/// Fills the `data` blob of chunk row `rowid`, inserted as a `zeroblob` of
/// exactly `data.len()` bytes in the open transaction, with `data`.
fn write_blob(db: NonNull<ffi::sqlite3>, rowid: i64, data: &[u8]) -> Result<(), sqlx::Error> {
    let blob = Blob::open(db, rowid, true)?;
    if blob.len() != data.len() {
        return Err(sqlx::Error::Protocol(format!(
            "chunk row {rowid} holds {} bytes, not {}",
            blob.len(),
            data.len()
        )));
    }
    let n = c_int::try_from(data.len())
        .map_err(|_| sqlx::Error::Protocol(format!("chunk row {rowid}: {} bytes", data.len())))?;
    // SAFETY: `data` is valid for `n` bytes and the blob exactly that long.
    let rc = unsafe {
        ffi::sqlite3_blob_write(blob.blob.as_ptr(), data.as_ptr().cast::<c_void>(), n, 0)
    };
    if rc != ffi::SQLITE_OK {
        return Err(CallError::last(db, rc));
    }
    Ok(())
}

/// Why a run was not staged.
#[derive(Debug)]
pub enum RunError {
    /// SQLite refused (full, read-only, I/O, busy past the timeout...).
    Sql(sqlx::Error),
    /// The upload is no longer staged at the run's offset (committed,
    /// discarded or advanced by someone else): nothing was written.
    Moved,
}

impl From<sqlx::Error> for RunError {
    fn from(error: sqlx::Error) -> Self {
        Self::Sql(error)
    }
}

/// Stages consecutive `chunks` of upload `upload_id` from byte `offset`
/// (its received count) in one transaction: each is inserted as a
/// `zeroblob` of its length and filled in place, then the upload's count
/// advances past them (only if it still stands at `offset`). Returns the new
/// count. On any failure the transaction is rolled back: no row of the run
/// is visible.
pub fn stage_run<C: AsRef<[u8]>>(
    handle: &mut LockedSqliteHandle<'_>,
    upload_id: i64,
    offset: u64,
    chunks: &[C],
    now_s: i64,
) -> Result<u64, RunError> {
    let db = handle.as_raw_handle();
    exec(db, c"BEGIN IMMEDIATE")?;
    let staged = insert_run(db, upload_id, offset, chunks, now_s).and_then(|end| {
        crash_points::reached(CrashPoint::ChunkStaging);
        exec(db, c"COMMIT").map_err(RunError::from).map(|()| end)
    });
    if staged.is_err() {
        rollback(db);
    }
    staged
}

fn insert_run<C: AsRef<[u8]>>(
    db: NonNull<ffi::sqlite3>,
    upload_id: i64,
    offset: u64,
    chunks: &[C],
    now_s: i64,
) -> Result<u64, RunError> {
    let mut insert = Statement::prepare(
        db,
        c"INSERT INTO upload_chunks (upload_id, byte_offset, data) VALUES (?1, ?2, zeroblob(?3))",
    )?;
    let mut end = offset;
    for chunk in chunks {
        let data = chunk.as_ref();
        insert.run(&[upload_id, to_i64(end)?, to_i64(data.len() as u64)?])?;
        // SAFETY: `db` is open and locked; the insert above just succeeded.
        let rowid = unsafe { ffi::sqlite3_last_insert_rowid(db.as_ptr()) };
        write_blob(db, rowid, data)?;
        end += data.len() as u64;
    }
    let mut advance = Statement::prepare(
        db,
        c"UPDATE uploads SET received = ?1, updated_at = ?2 WHERE id = ?3 AND state = 'staging' AND received = ?4",
    )?;
    advance.run(&[to_i64(end)?, now_s, upload_id, to_i64(offset)?])?;
    // SAFETY: `db` is open and locked.
    if unsafe { ffi::sqlite3_changes(db.as_ptr()) } != 1 {
        return Err(RunError::Moved);
    }
    Ok(end)
}

fn to_i64(n: u64) -> Result<i64, sqlx::Error> {
    i64::try_from(n).map_err(|_| sqlx::Error::Protocol(format!("{n} is past SQLite's integers")))
}

/// Runs SQL without parameters or rows (transaction control).
fn exec(db: NonNull<ffi::sqlite3>, sql: &CStr) -> Result<(), sqlx::Error> {
    Statement::prepare(db, sql)?.run(&[])
}

/// Rolls back the open transaction, if SQLite has not already (it does by
/// itself after some errors, e.g. a full disk). Should the rollback fail,
/// the connection stays inside the transaction: the caller must not return
/// it to the pool ([`in_transaction`]).
fn rollback(db: NonNull<ffi::sqlite3>) {
    if in_transaction_raw(db)
        && let Err(error) = exec(db, c"ROLLBACK")
    {
        tracing::error!(%error, "rolling back a failed chunk run failed");
    }
}

/// Whether the connection is inside a transaction (a connection in that
/// state after a failed run must be closed, not pooled: the next user would
/// write inside the failed run's transaction).
pub fn in_transaction(handle: &mut LockedSqliteHandle<'_>) -> bool {
    in_transaction_raw(handle.as_raw_handle())
}

fn in_transaction_raw(db: NonNull<ffi::sqlite3>) -> bool {
    // SAFETY: `db` is open and locked by the caller.
    unsafe { ffi::sqlite3_get_autocommit(db.as_ptr()) == 0 }
}

/// A prepared statement, finalized on drop.
struct Statement {
    db: NonNull<ffi::sqlite3>,
    stmt: NonNull<ffi::sqlite3_stmt>,
}

impl Statement {
    fn prepare(db: NonNull<ffi::sqlite3>, sql: &CStr) -> Result<Self, sqlx::Error> {
        let mut stmt = std::ptr::null_mut();
        // SAFETY: `db` is open and locked by the caller; `sql` is
        // NUL-terminated (length -1); `stmt` receives the statement.
        let rc = unsafe {
            ffi::sqlite3_prepare_v2(
                db.as_ptr(),
                sql.as_ptr(),
                -1,
                &raw mut stmt,
                std::ptr::null_mut(),
            )
        };
        match NonNull::new(stmt) {
            Some(stmt) if rc == ffi::SQLITE_OK => Ok(Self { db, stmt }),
            Some(stmt) => {
                let error = CallError::last(db, rc);
                drop(Self { db, stmt });
                Err(error)
            }
            None => Err(CallError::last(db, rc)),
        }
    }

    /// Binds `params` to ?1.. and steps the statement to its end (it must
    /// return no rows), then resets it for the next run.
    fn run(&mut self, params: &[i64]) -> Result<(), sqlx::Error> {
        let stmt = self.stmt.as_ptr();
        for (i, value) in params.iter().enumerate() {
            // SAFETY: `stmt` is a live statement; SQLite checks the index.
            let rc = unsafe { ffi::sqlite3_bind_int64(stmt, i as c_int + 1, *value) };
            if rc != ffi::SQLITE_OK {
                return Err(CallError::last(self.db, rc));
            }
        }
        // SAFETY: `stmt` is a live statement with all parameters bound.
        let rc = unsafe { ffi::sqlite3_step(stmt) };
        // Read before the reset, which may replace the connection's error.
        let result = if rc == ffi::SQLITE_DONE {
            Ok(())
        } else {
            Err(CallError::last(self.db, rc))
        };
        // SAFETY: as above; the bindings stay, and the next run replaces them.
        unsafe { ffi::sqlite3_reset(stmt) };
        result
    }
}

impl Drop for Statement {
    fn drop(&mut self) {
        // SAFETY: the statement is live and finalized exactly once, here.
        unsafe {
            ffi::sqlite3_finalize(self.stmt.as_ptr());
        }
    }
}
