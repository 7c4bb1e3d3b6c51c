//! The augmentation grid of the report, laid out like the paper's Fig. 5:
//! one row per augmented map, columns `input frame → semantic map → map with
//! inserted instances → painted in robot 1's style → … robot n's style`.
//!
//! The input frame is the robot's own (the demo has it on disk: it is never
//! uploaded); everything to its right comes from the cloud's stored artifacts.
//!
//! Also the quality filter's examples: per style, kept and removed paintings,
//! each above its map.

use image::{GenericImage, Rgb, RgbImage};

/// Pixels between cells and around the grid.
const GAP: u32 = 2;
/// Background of the gaps.
const BACKGROUND: Rgb<u8> = Rgb([255, 255, 255]);

/// One row of the grid.
#[derive(Debug, Clone)]
pub struct GridRow {
    /// The source robot's camera frame.
    pub frame: RgbImage,
    /// Its semantic map as the robot uploaded it.
    pub semantic: Vec<u8>,
    /// The map after Where/What inserted instances.
    pub augmented: Vec<u8>,
    /// The augmented map painted in each robot's style, in robot order.
    pub painted: Vec<RgbImage>,
}

/// Why a grid could not be built.
#[derive(Debug, thiserror::Error)]
pub enum GridError {
    /// No rows.
    #[error("the augmentation grid has no rows")]
    Empty,
    /// A cell of another size than the frames.
    #[error("row {row}: {what} is {got}, the frames are {want}")]
    Size {
        /// Row index.
        row: usize,
        /// Which cell.
        what: String,
        /// Its size.
        got: String,
        /// The frame size.
        want: String,
    },
}

/// A semantic map (row-major train ids) in the Cityscapes palette.
fn colourise(map: &[u8], width: u32, height: u32) -> RgbImage {
    RgbImage::from_fn(width, height, |x, y| {
        Rgb(parl_sim::classes::color(map[(y * width + x) as usize]))
    })
}

fn check(row: usize, what: &str, got: (u32, u32), want: (u32, u32)) -> Result<(), GridError> {
    if got == want {
        return Ok(());
    }
    Err(GridError::Size {
        row,
        what: what.to_owned(),
        got: format!("{}×{}", got.1, got.0),
        want: format!("{}×{}", want.1, want.0),
    })
}

/// Lays the rows out; every cell must have the size of the first frame, and
/// rows may have different numbers of styles (missing cells stay blank).
pub fn augmentation_grid(rows: &[GridRow]) -> Result<RgbImage, GridError> {
    let first = rows.first().ok_or(GridError::Empty)?;
    let (w, h) = first.frame.dimensions();
    let columns = 3 + rows.iter().map(|r| r.painted.len()).max().unwrap_or(0) as u32;
    let mut grid = RgbImage::from_pixel(
        GAP + columns * (w + GAP),
        GAP + rows.len() as u32 * (h + GAP),
        BACKGROUND,
    );
    for (i, row) in rows.iter().enumerate() {
        check(i, "the frame", row.frame.dimensions(), (w, h))?;
        for (what, map) in [
            ("the semantic map", &row.semantic),
            ("the augmented map", &row.augmented),
        ] {
            if map.len() != (w * h) as usize {
                return Err(GridError::Size {
                    row: i,
                    what: what.to_owned(),
                    got: format!("{} pixels", map.len()),
                    want: format!("{} pixels", w * h),
                });
            }
        }
        let mut cells = vec![
            row.frame.clone(),
            colourise(&row.semantic, w, h),
            colourise(&row.augmented, w, h),
        ];
        for (j, painted) in row.painted.iter().enumerate() {
            check(i, &format!("style {j}"), painted.dimensions(), (w, h))?;
            cells.push(painted.clone());
        }
        let y = GAP + i as u32 * (h + GAP);
        for (c, cell) in cells.iter().enumerate() {
            let x = GAP + c as u32 * (w + GAP);
            grid.copy_from(cell, x, y)
                .expect("cells are checked to fit their slot");
        }
    }
    Ok(grid)
}

/// One painting the quality filter judged.
#[derive(Debug, Clone)]
pub struct FilterExample {
    /// Its score.
    pub score: f32,
    /// The painting.
    pub painting: RgbImage,
    /// The map it was painted from (row-major train ids).
    pub map: Vec<u8>,
}

/// Some of one style's kept and removed paintings.
#[derive(Debug, Clone)]
pub struct FilterExamples {
    /// The robot whose style they are in.
    pub style_robot: i64,
    /// Kept paintings, highest score first.
    pub kept: Vec<FilterExample>,
    /// Removed paintings, lowest score first.
    pub removed: Vec<FilterExample>,
}

/// Columns left blank between the kept and the removed paintings.
const FILTER_DIVIDER: u32 = 1;

/// One row per style: its kept paintings, a blank column, its removed ones;
/// each painting above its colourised map. Every image must have the size
/// of the first.
pub fn filter_grid(rows: &[FilterExamples]) -> Result<RgbImage, GridError> {
    let first = rows
        .iter()
        .flat_map(|r| r.kept.iter().chain(&r.removed))
        .next()
        .ok_or(GridError::Empty)?;
    let (w, h) = first.painting.dimensions();
    let kept_columns = rows.iter().map(|r| r.kept.len()).max().unwrap_or(0) as u32;
    let removed_columns = rows.iter().map(|r| r.removed.len()).max().unwrap_or(0) as u32;
    let columns = kept_columns + FILTER_DIVIDER + removed_columns;
    let mut grid = RgbImage::from_pixel(
        GAP + columns * (w + GAP),
        GAP + rows.len() as u32 * (2 * h + GAP),
        BACKGROUND,
    );
    for (i, row) in rows.iter().enumerate() {
        let y = GAP + i as u32 * (2 * h + GAP);
        let cells = row
            .kept
            .iter()
            .enumerate()
            .map(|(c, e)| (c as u32, e))
            .chain(
                row.removed
                    .iter()
                    .enumerate()
                    .map(|(c, e)| (kept_columns + FILTER_DIVIDER + c as u32, e)),
            );
        for (column, example) in cells {
            check(i, "a painting", example.painting.dimensions(), (w, h))?;
            if example.map.len() != (w * h) as usize {
                return Err(GridError::Size {
                    row: i,
                    what: "a painting's map".to_owned(),
                    got: format!("{} pixels", example.map.len()),
                    want: format!("{} pixels", w * h),
                });
            }
            let x = GAP + column * (w + GAP);
            grid.copy_from(&example.painting, x, y)
                .expect("cells are checked to fit their slot");
            grid.copy_from(&colourise(&example.map, w, h), x, y + h)
                .expect("cells are checked to fit their slot");
        }
    }
    Ok(grid)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(w: u32, h: u32, styles: usize) -> GridRow {
        GridRow {
            frame: RgbImage::from_pixel(w, h, Rgb([10, 20, 30])),
            semantic: vec![0; (w * h) as usize],
            augmented: vec![13; (w * h) as usize],
            painted: (0..styles)
                .map(|j| RgbImage::from_pixel(w, h, Rgb([j as u8 * 50, 0, 0])))
                .collect(),
        }
    }

    #[test]
    fn cells_land_in_their_columns() {
        let grid = augmentation_grid(&[row(8, 4, 3), row(8, 4, 2)]).expect("grid");
        assert_eq!(grid.dimensions(), (2 + 6 * 10, 2 + 2 * 6));
        assert_eq!(*grid.get_pixel(2, 2), Rgb([10, 20, 30]), "frame first");
        assert_eq!(
            *grid.get_pixel(2 + 2 * 10, 2),
            Rgb(parl_sim::classes::color(13)),
            "augmented map in the palette"
        );
        assert_eq!(
            *grid.get_pixel(2 + 5 * 10, 2),
            Rgb([100, 0, 0]),
            "third style"
        );
        assert_eq!(
            *grid.get_pixel(2 + 5 * 10, 8),
            BACKGROUND,
            "second row has two styles"
        );
    }

    #[test]
    fn mismatched_cells_are_refused() {
        let mut bad = row(8, 4, 1);
        bad.painted[0] = RgbImage::new(4, 4);
        assert!(matches!(
            augmentation_grid(&[row(8, 4, 1), bad]),
            Err(GridError::Size { row: 1, .. })
        ));
        assert!(matches!(augmentation_grid(&[]), Err(GridError::Empty)));
    }

    #[test]
    fn filter_examples_sit_left_when_kept_and_right_when_removed() {
        let (w, h) = (4, 2);
        let example = |v: u8| FilterExample {
            score: f32::from(v) / 255.,
            painting: RgbImage::from_pixel(w, h, Rgb([v, v, v])),
            map: vec![0; (w * h) as usize],
        };
        let rows = [
            FilterExamples {
                style_robot: 1,
                kept: vec![example(10), example(20)],
                removed: vec![example(30)],
            },
            FilterExamples {
                style_robot: 2,
                kept: vec![],
                removed: vec![example(40)],
            },
        ];
        let g = filter_grid(&rows).expect("a grid of equal-sized paintings");
        assert_eq!(
            g.dimensions(),
            (GAP + 4 * (w + GAP), GAP + 2 * (2 * h + GAP))
        );
        let at = |column: u32, row: u32| {
            g.get_pixel(GAP + column * (w + GAP), GAP + row * (2 * h + GAP))
                .0
        };
        assert_eq!(at(0, 0), [10; 3]);
        assert_eq!(at(1, 0), [20; 3]);
        assert_eq!(at(2, 0), BACKGROUND.0);
        assert_eq!(at(3, 0), [30; 3]);
        assert_eq!(at(0, 1), BACKGROUND.0);
        assert_eq!(at(3, 1), [40; 3]);
        let mut bad = rows.clone();
        bad[1].removed[0].map.pop();
        assert!(matches!(
            filter_grid(&bad),
            Err(GridError::Size { row: 1, .. })
        ));
        assert!(matches!(filter_grid(&[]), Err(GridError::Empty)));
    }
}
