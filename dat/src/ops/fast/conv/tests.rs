//! The kernels against their definitions and each other's adjoints.

use super::columns::*;
use super::products::*;
use super::*;

fn values(n: usize, seed: f32) -> Vec<f32> {
    (0..n).map(|i| ((i as f32 + seed) * 0.731).sin()).collect()
}

/// im2col against its definition and col2im as its adjoint (`⟨im2col x, c⟩ = ⟨x,
/// col2im c⟩`), for strides 1–3 (the phase split), widths below the stride and a row
/// stride wider than the plane (grouped samples).
#[test]
fn im2col_matches_its_definition_and_col2im_is_its_adjoint() {
    let shapes = [
        (2, 7, 9, 3, 1, 1),
        (3, 8, 11, 5, 2, 0),
        (1, 9, 10, 4, 2, 2),
        (2, 7, 13, 3, 3, 1),
        (1, 5, 1, 1, 2, 0),
        (2, 6, 2, 2, 3, 1),
        // Rows of 8–64 floats with zero margins, stride 2 and 1, and a row of 70.
        (2, 5, 40, 4, 2, 2),
        (1, 4, 17, 7, 1, 3),
        (1, 3, 70, 3, 1, 1),
    ];
    for (case, (c, h, w, k, s, p)) in shapes.into_iter().enumerate() {
        let oh = (h + 2 * p - k) / s + 1;
        let ow = (w + 2 * p - k) / s + 1;
        let plane = oh * ow;
        let ld = plane + 3;
        let rows = c * k * k;
        let x = values(c * h * w, case as f32);
        let mut col = vec![f32::NAN; rows * ld];
        im2col(&x, c, h, w, k, s, p, oh, ow, ld, &mut col);
        for ci in 0..c {
            for ky in 0..k {
                for kx in 0..k {
                    for oy in 0..oh {
                        for ox in 0..ow {
                            let iy = (oy * s + ky) as isize - p as isize;
                            let ix = (ox * s + kx) as isize - p as isize;
                            let inside =
                                (0..h as isize).contains(&iy) && (0..w as isize).contains(&ix);
                            let want = if inside {
                                x[(ci * h + iy as usize) * w + ix as usize]
                            } else {
                                0.
                            };
                            let r = (ci * k + ky) * k + kx;
                            assert_eq!(col[r * ld + oy * ow + ox], want, "case {case}");
                        }
                    }
                }
            }
        }
        let probe = values(rows * ld, 100. + case as f32);
        let mut back = vec![f32::NAN; c * h * w];
        col2im(&probe, c, h, w, k, s, p, oh, ow, ld, &mut back);
        let lhs: f64 = (0..rows)
            .flat_map(|r| (0..plane).map(move |j| r * ld + j))
            .map(|i| col[i] as f64 * probe[i] as f64)
            .sum();
        let rhs: f64 = x
            .iter()
            .zip(&back)
            .map(|(a, b)| *a as f64 * *b as f64)
            .sum();
        assert!(
            (lhs - rhs).abs() < 1e-4 * (1. + lhs.abs()),
            "case {case}: {lhs} vs {rhs}"
        );
    }
}

#[test]
fn samples_are_grouped_only_on_small_planes_and_within_limits() {
    let geom = |c_in, oh, ow, k| ConvGeometry {
        c_in,
        h: oh,
        w: ow,
        c_out: 8,
        oh,
        ow,
        k,
        stride: 1,
        pad: k / 2,
    };
    assert_eq!(group_size(8, &geom(4, 64, 128, 3)), 1);
    assert_eq!(group_size(1, &geom(4, 3, 3, 3)), 1);
    let small = geom(128, 10, 18, 4);
    let gs = group_size(8, &small);
    assert!((2..=8).contains(&gs), "{gs}");
    assert!(gs * small.kdim() * small.out_plane() <= GROUP_FLOATS);
    // A huge column matrix per sample stays ungrouped.
    assert_eq!(group_size(8, &geom(4096, 30, 30, 3)), 1);
}
