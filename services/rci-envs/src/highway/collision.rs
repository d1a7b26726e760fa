//! Collision geometry of highway-env's `utils.py` (separating-axis test of two vehicles'
//! rectangles, with the translation that separates them), kept apart from the simulation
//! core that calls it. Formulas and evaluation order mirror highway-env 1.12.1.

use super::sim::{LENGTH, Veh, WIDTH};

/// `RoadObject.polygon()`: the 4 corners (rotation @ local corners + position), closed by the
/// first corner again.
#[inline]
pub(crate) fn polygon(v: &Veh) -> [[f64; 2]; 5] {
    let (c, s) = (v.cos_h, v.sin_h);
    let local = [
        [-LENGTH / 2.0, -WIDTH / 2.0],
        [-LENGTH / 2.0, WIDTH / 2.0],
        [LENGTH / 2.0, WIDTH / 2.0],
        [LENGTH / 2.0, -WIDTH / 2.0],
    ];
    let mut p = [[0.0; 2]; 5];
    for (k, q) in local.iter().enumerate() {
        p[k] = [c * q[0] + (-s) * q[1] + v.x, s * q[0] + c * q[1] + v.y];
    }
    p[4] = p[0];
    p
}

/// `utils.project_polygon`.
#[inline]
fn project_polygon(poly: &[[f64; 2]; 5], axis: [f64; 2]) -> (f64, f64) {
    let mut min_p = f64::NAN;
    let mut max_p = f64::NAN;
    for (k, p) in poly.iter().enumerate() {
        let projected = p[0] * axis[0] + p[1] * axis[1];
        if k == 0 || projected < min_p {
            min_p = projected;
        }
        if k == 0 || projected > max_p {
            max_p = projected;
        }
    }
    (min_p, max_p)
}

/// `utils.interval_distance`.
#[inline]
fn interval_distance(min_a: f64, max_a: f64, min_b: f64, max_b: f64) -> f64 {
    if min_a < min_b {
        min_b - max_a
    } else {
        min_a - max_b
    }
}

/// `utils.are_polygons_intersecting` (separating axis theorem with displacements):
/// (intersecting, will_intersect, translation; the translation is only meaningful when
/// will_intersect).
pub(crate) fn are_polygons_intersecting(
    a: &[[f64; 2]; 5],
    b: &[[f64; 2]; 5],
    disp_a: [f64; 2],
    disp_b: [f64; 2],
) -> (bool, bool, [f64; 2]) {
    let mut intersecting = true;
    let mut will_intersect = true;
    let mut min_distance = f64::INFINITY;
    let mut translation_axis = [0.0, 0.0];
    let mut centre_diff: Option<[f64; 2]> = None;
    let dd = [disp_a[0] - disp_b[0], disp_a[1] - disp_b[1]];
    'outer: for poly in [a, b] {
        for e in 0..4 {
            let (p1, p2) = (poly[e], poly[e + 1]);
            let mut normal = [-p2[1] + p1[1], p2[0] - p1[0]];
            let norm = (normal[0] * normal[0] + normal[1] * normal[1]).sqrt();
            normal = [normal[0] / norm, normal[1] / norm];
            let (mut min_a, mut max_a) = project_polygon(a, normal);
            let (min_b, max_b) = project_polygon(b, normal);
            if interval_distance(min_a, max_a, min_b, max_b) > 0.0 {
                intersecting = false;
            }
            let velocity_projection = normal[0] * dd[0] + normal[1] * dd[1];
            if velocity_projection < 0.0 {
                min_a += velocity_projection;
            } else {
                max_a += velocity_projection;
            }
            let distance = interval_distance(min_a, max_a, min_b, max_b);
            if distance > 0.0 {
                will_intersect = false;
            }
            if !intersecting && !will_intersect {
                // Python breaks the inner loop, then breaks again at the first edge of b:
                // the translation is unused either way.
                break 'outer;
            }
            if distance.abs() < min_distance {
                min_distance = distance.abs();
                let d = *centre_diff.get_or_insert_with(|| {
                    let ca = mean4(a);
                    let cb = mean4(b);
                    [ca[0] - cb[0], ca[1] - cb[1]]
                });
                translation_axis = if d[0] * normal[0] + d[1] * normal[1] > 0.0 {
                    normal
                } else {
                    [-normal[0], -normal[1]]
                };
            }
        }
    }
    let translation = if will_intersect {
        [
            min_distance * translation_axis[0],
            min_distance * translation_axis[1],
        ]
    } else {
        [0.0, 0.0]
    };
    (intersecting, will_intersect, translation)
}

/// `polygon[:-1].mean(axis=0)`: sequential sum of the 4 corners, divided by 4.
#[inline]
fn mean4(p: &[[f64; 2]; 5]) -> [f64; 2] {
    [
        (((p[0][0] + p[1][0]) + p[2][0]) + p[3][0]) / 4.0,
        (((p[0][1] + p[1][1]) + p[2][1]) + p[3][1]) / 4.0,
    ]
}
