//! `parl experiment`: the paper's comparisons, measured.

pub mod augmentation;
