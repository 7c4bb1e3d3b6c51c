//! PARL client.
