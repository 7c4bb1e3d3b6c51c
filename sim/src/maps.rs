//! Derived maps and statistics that the DAT models and the server need.

use image::Luma;

use crate::classes::{self, NUM_CLASSES};
use crate::render::{InstanceMap, SemanticMap};

/// Pix2PixHD's boundary channel: 255 where a pixel's instance id differs from
/// any 4-neighbour's, else 0. Stuff pixels (instance 0) use their semantic
/// class instead, so boundaries between stuff classes count too when
/// `semantic` is given.
pub fn instance_edges(instance: &InstanceMap, semantic: Option<&SemanticMap>) -> SemanticMap {
    let (w, h) = instance.dimensions();
    let key = |x: u32, y: u32| -> u32 {
        let id = instance.get_pixel(x, y).0[0] as u32;
        match (id, semantic) {
            (0, Some(s)) => 1 << 16 | s.get_pixel(x, y).0[0] as u32,
            _ => id,
        }
    };
    SemanticMap::from_fn(w, h, |x, y| {
        let k = key(x, y);
        let differs = (x > 0 && key(x - 1, y) != k)
            || (x + 1 < w && key(x + 1, y) != k)
            || (y > 0 && key(x, y - 1) != k)
            || (y + 1 < h && key(x, y + 1) != k);
        Luma([if differs { 255 } else { 0 }])
    })
}

/// Pixel count per class id (ignore pixels are not counted).
pub fn class_histogram(semantic: &SemanticMap) -> [u64; NUM_CLASSES] {
    let mut counts = [0u64; NUM_CLASSES];
    for p in semantic.pixels() {
        if let Some(c) = counts.get_mut(p.0[0] as usize) {
            *c += 1;
        }
    }
    counts
}

/// Number of distinct instances per thing class.
pub fn instance_counts(instance: &InstanceMap) -> [u32; NUM_CLASSES] {
    let mut ids: Vec<u16> = instance
        .pixels()
        .map(|p| p.0[0])
        .filter(|&i| i != 0)
        .collect();
    ids.sort_unstable();
    ids.dedup();
    let mut counts = [0u32; NUM_CLASSES];
    for class in ids.into_iter().filter_map(classes::instance_class) {
        if let Some(c) = counts.get_mut(class as usize) {
            *c += 1;
        }
    }
    counts
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edges_mark_instance_and_class_boundaries() {
        let mut inst = InstanceMap::new(6, 3);
        let mut sem = SemanticMap::new(6, 3);
        for y in 0..3 {
            inst.put_pixel(1, y, Luma([13000]));
            inst.put_pixel(2, y, Luma([13001]));
            sem.put_pixel(1, y, Luma([classes::CAR]));
            sem.put_pixel(2, y, Luma([classes::CAR]));
            sem.put_pixel(5, y, Luma([classes::SKY]));
        }
        let e = instance_edges(&inst, Some(&sem));
        let row: Vec<u8> = (0..6).map(|x| e.get_pixel(x, 1).0[0]).collect();
        assert_eq!(row, vec![255, 255, 255, 255, 255, 255]);
        let e = instance_edges(&inst, None);
        let row: Vec<u8> = (0..6).map(|x| e.get_pixel(x, 1).0[0]).collect();
        assert_eq!(row, vec![255, 255, 255, 255, 0, 0]);
        assert_eq!(instance_counts(&inst)[classes::CAR as usize], 2);
        assert_eq!(class_histogram(&sem)[classes::SKY as usize], 3);
    }
}
