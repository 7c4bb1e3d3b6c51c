//! PARL server.
