//! Access to Candle's CPU storage for the custom ops.

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, Layout, Result};

/// The f32 elements of a contiguous tensor (the public entry points make every input
/// contiguous before applying an op).
pub fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = s else {
        candle_core::bail!("fast ops: expected f32 storage, got {:?}", s.dtype())
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("fast ops: expected a contiguous tensor, got {l:?}"),
    }
}

/// Worker threads available for splitting a batch (rayon's global pool, which honours
/// `RAYON_NUM_THREADS` as Candle does).
pub fn pool_threads() -> usize {
    rayon::current_num_threads()
}
