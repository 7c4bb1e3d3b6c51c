//! The Python robot SDK (`clients/python`) in tests: which interpreter has
//! `parl_client` installed, and where the SDK's sources are.

use std::path::PathBuf;

/// The interpreter named by `PARL_PYTHON` (a virtual environment with
/// `clients/python` installed, as `.ci/run` makes one).
///
/// Without it a test of the SDK cannot run: outside CI the test says so on
/// stderr and the caller returns; under CI (`CI` set) it fails, so the SDK is
/// never silently left untested there.
pub fn interpreter(test: &str) -> Option<PathBuf> {
    match std::env::var_os("PARL_PYTHON") {
        Some(path) => Some(PathBuf::from(path)),
        None if std::env::var_os("CI").is_some() => {
            panic!("{test}: CI must set PARL_PYTHON to a Python with clients/python installed")
        }
        None => {
            eprintln!(
                "{test}: skipped, PARL_PYTHON is not set (python3 -m venv V && \
                 V/bin/pip install './clients/python[test]' && PARL_PYTHON=V/bin/python)"
            );
            None
        }
    }
}

/// `clients/python` of this checkout.
pub fn sdk_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../clients/python")
}
