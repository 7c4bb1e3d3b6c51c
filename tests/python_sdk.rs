//! The Python robot SDK's own tests (`clients/python/tests`, pytest) against
//! a real server on loopback: registration, resumed uploads and downloads
//! with their SHA-256 checks, isolation between robots. Needs `PARL_PYTHON`
//! (see `parl_test_support::python`).

mod common;

use common::ENROLLMENT_KEY;
use parl_test_support::python;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_python_sdk_passes_its_tests_against_the_real_server() {
    let Some(python) = python::interpreter("the_python_sdk_passes_its_tests") else {
        return;
    };
    let server = common::TestServer::start().await;
    let output = tokio::process::Command::new(&python)
        .args(["-m", "pytest", "-q", "-p", "no:cacheprovider", "tests"])
        .current_dir(python::sdk_dir())
        .env("PARL_TEST_SERVER", &server.url)
        .env("PARL_TEST_ENROLLMENT_KEY", ENROLLMENT_KEY)
        .env("PARL_TEST_REQUIRE_SERVER", "1")
        .env("PYTHONDONTWRITEBYTECODE", "1")
        .kill_on_drop(true)
        .output()
        .await
        .expect("run pytest");
    let stdout = String::from_utf8_lossy(&output.stdout);
    eprintln!("{stdout}{}", String::from_utf8_lossy(&output.stderr));
    assert!(output.status.success(), "pytest failed: {}", output.status);
    assert!(
        !stdout.contains("skipped"),
        "no SDK test may skip against a server"
    );
    server.stop().await;
}
