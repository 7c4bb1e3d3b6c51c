//! PARL robot side: connection to the server, the robot's state file,
//! resumable artifact transfers, and the robot's part of a round
//! ([`pipeline`]). The `parl-client` binary is a thin CLI over this library.

pub mod cli;
pub mod connection;
pub mod pipeline;
pub mod robot_state;
pub mod run_cmd;
pub mod sim_cmd;
pub mod transfer;

pub use connection::{Connection, ConnectionError, Tls};
pub use robot_state::{RobotState, StateFileError};
pub use transfer::{
    TransferError, download_to_file, download_to_file_with_progress, sha256_file, upload_file,
    upload_file_hashed, upload_file_with_progress,
};
