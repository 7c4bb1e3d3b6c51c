//! PARL world: see the crate description.
