//! PARL's DAT network and steering policy, all in Candle.
//!
//! Model code takes its weights through a `VarBuilder` and never touches files, the
//! network or the CLI; every convolution goes through [`ops`].

pub mod ops;
