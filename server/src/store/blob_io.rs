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
//! The calls run on the calling thread while the connection's worker waits;
//! they are memory copies of at most a chunk.

use std::borrow::Cow;
use std::ffi::{CStr, c_int, c_void};
use std::ptr::NonNull;

use libsqlite3_sys as ffi;
use sqlx::error::{DatabaseError, ErrorKind};
use sqlx::sqlite::LockedSqliteHandle;

/// A failed blob call, with SQLite's extended result code (so storage
/// faults such as `SQLITE_FULL` map to the same statuses as elsewhere).
#[derive(Debug, thiserror::Error)]
#[error("{message} (SQLite code {code})")]
pub struct BlobError {
    code: c_int,
    message: String,
}

impl BlobError {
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

impl DatabaseError for BlobError {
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
                let error = BlobError::last(db, rc);
                drop(Self { blob });
                Err(error)
            }
            None => Err(BlobError::last(db, rc)),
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
        return Err(BlobError::last(db, rc));
    }
    // SAFETY: the read above initialised all `len` bytes.
    unsafe { buf.set_len(len) };
    Ok(buf)
}

/// Fills the `data` blob of chunk row `rowid`, inserted as a `zeroblob` of
/// exactly `data.len()` bytes in the open transaction, with `data`.
pub fn write_blob(
    handle: &mut LockedSqliteHandle<'_>,
    rowid: i64,
    data: &[u8],
) -> Result<(), sqlx::Error> {
    let db = handle.as_raw_handle();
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
        return Err(BlobError::last(db, rc));
    }
    Ok(())
}
