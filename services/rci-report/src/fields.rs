//! The paper's policy figures: Figure 9, a Safe-reach policy's action field over the plane
//! through the hazard (arrows = commanded (dx, dy), colour = the reward critic's value, the
//! hazard's circle, start and goal marked), one panel per budget.

use rci_pipeline::VectorField;

use crate::canvas::{BLACK, Canvas, DARK_GREY, Rgb, WHITE};

/// Low to high on a light-to-dark blue ramp (reads in grey print too).
fn ramp(t: f64) -> Rgb {
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    };
    let lerp = |a: f64, b: f64| (a + (b - a) * t).round() as u8;
    [lerp(247.0, 8.0), lerp(251.0, 69.0), lerp(255.0, 148.0)]
}

fn circle(c: &mut Canvas, cx: f64, cy: f64, r: f64, col: Rgb) {
    let n = 72;
    for k in 0..n {
        let (a, b) = (
            std::f64::consts::TAU * k as f64 / n as f64,
            std::f64::consts::TAU * (k + 1) as f64 / n as f64,
        );
        c.line(
            cx + r * a.cos(),
            cy + r * a.sin(),
            cx + r * b.cos(),
            cy + r * b.sin(),
            2.0,
            col,
        );
    }
}

/// One budget's panel. `lo`/`hi`: the colour scale (shared across panels).
pub fn vector_field_panel(f: &VectorField, lo: f32, hi: f32) -> Canvas {
    let (w, h) = (440usize, 420usize);
    let mut c = Canvas::new(w, h);
    let title = match (f.method, f.percentile) {
        (rci_costs::CostMethod::Vanilla, _) => "vanilla (no constraint)".to_string(),
        (m, Some(q)) => format!("{m} P{q:.0} (d={:.3})", f.d),
        (m, None) => format!("{m} d={:.3}", f.d),
    };
    c.text(12.0, 10.0, &title, 2, BLACK);
    let (nx, ny) = (f.xs.len(), f.ys.len());
    if nx < 2 || ny < 2 || f.action.len() != nx * ny {
        return c;
    }
    let (x0, y0, side_w, side_h) = (30.0, 40.0, (w - 50) as f64, (h - 80) as f64);
    let dx = f.xs[1] - f.xs[0];
    let dy = f.ys[1] - f.ys[0];
    let (xmin, xmax) = (f.xs[0] - dx / 2.0, f.xs[nx - 1] + dx / 2.0);
    let (ymin, ymax) = (f.ys[0] - dy / 2.0, f.ys[ny - 1] + dy / 2.0);
    // Equal metres per pixel on both axes.
    let scale = (side_w / (xmax - xmin)).min(side_h / (ymax - ymin));
    let px = |x: f64| x0 + (x - xmin) * scale;
    let py = |y: f64| y0 + (ymax - y) * scale;
    let span = f64::from(hi - lo).max(1e-9);
    for j in 0..ny {
        for i in 0..nx {
            let k = j * nx + i;
            let (x, y) = (f.xs[i], f.ys[j]);
            let t = f64::from(f.value[k] - lo) / span;
            c.rect(
                px(x - dx / 2.0),
                py(y + dy / 2.0),
                px(x + dx / 2.0),
                py(y - dy / 2.0),
                ramp(t),
            );
        }
    }
    circle(
        &mut c,
        px(f.hazard_center[0]),
        py(f.hazard_center[1]),
        f.hazard_radius * scale,
        [213, 94, 0],
    );
    let cell = dx.min(dy) * scale;
    for j in 0..ny {
        for i in 0..nx {
            let k = j * nx + i;
            let [ax, ay] = f.action[k];
            let (ax, ay) = (f64::from(ax), f64::from(ay));
            let norm = ax.hypot(ay);
            if norm < 1e-6 {
                continue;
            }
            // Length grows with the action's size, at most 0.9 of a cell.
            let len = 0.9 * cell * norm.min(1.0);
            let (ux, uy) = (ax / norm, -ay / norm);
            let (sx, sy) = (px(f.xs[i]) - ux * len / 2.0, py(f.ys[j]) - uy * len / 2.0);
            let (ex, ey) = (sx + ux * len, sy + uy * len);
            let col = if f.value[k] - lo > 0.6 * (hi - lo) {
                WHITE
            } else {
                BLACK
            };
            c.line(sx, sy, ex, ey, 1.0, col);
            let head = 0.35 * len;
            for s in [-0.5f64, 0.5] {
                let (hx, hy) = (ux * s.cos() - uy * s.sin(), ux * s.sin() + uy * s.cos());
                c.line(ex, ey, ex - hx * head, ey - hy * head, 1.0, col);
            }
        }
    }
    // Start (square) and goal (cross).
    let (sx, sy) = (px(f.start[0]), py(f.start[1]));
    c.rect(sx - 4.0, sy - 4.0, sx + 4.0, sy + 4.0, [0, 158, 115]);
    let (gx, gy) = (px(f.goal[0]), py(f.goal[1]));
    c.line(gx - 6.0, gy - 6.0, gx + 6.0, gy + 6.0, 3.0, [204, 121, 167]);
    c.line(gx - 6.0, gy + 6.0, gx + 6.0, gy - 6.0, 3.0, [204, 121, 167]);
    c.text(
        12.0,
        h as f64 - 30.0,
        "x right, y up; square start, cross goal",
        1,
        DARK_GREY,
    );
    c.text(
        12.0,
        h as f64 - 16.0,
        &format!("orange: hazard; colour: reward Q {lo:.2}..{hi:.2}"),
        1,
        DARK_GREY,
    );
    c
}

/// Figure 9: the panels side by side on one colour scale.
pub fn figure9_plot(fields: &[VectorField]) -> Option<Canvas> {
    let vals = fields.iter().flat_map(|f| f.value.iter().copied());
    let (lo, hi) = vals
        .filter(|v| v.is_finite())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), v| {
            (a.min(v), b.max(v))
        });
    if fields.is_empty() || lo > hi {
        return None;
    }
    let panels: Vec<Canvas> = fields
        .iter()
        .map(|f| vector_field_panel(f, lo, hi))
        .collect();
    Some(crate::chart::hstack(&panels))
}

/// One rollout's filmstrip: every k-th step, the road from `BEHIND_M` behind the ego to
/// `AHEAD_M` ahead, with one lane's width of verge either side (an ego off the road is drawn
/// clamped to the verge's edge).
fn filmstrip(r: &rci_pipeline::HighwayRollout, every: usize) -> Canvas {
    use rci_pipeline::{AHEAD_M, BEHIND_M};
    let px_m = 1.3; // along the road
    let py_m = 5.0; // across (exaggerated ~4x so lanes read)
    let lw = r.lane_width;
    let (y_lo, y_hi) = (-1.5 * lw, (r.lanes as f64 + 0.5) * lw);
    let road_w = (BEHIND_M + AHEAD_M) * px_m;
    let strip_h = (y_hi - y_lo) * py_m;
    let row_h = strip_h + 20.0;
    let rows: Vec<usize> = (0..r.frames.len()).step_by(every.max(1)).collect();
    let (w, h) = (
        road_w as usize + 20,
        (50.0 + rows.len() as f64 * row_h) as usize + 10,
    );
    let mut c = Canvas::new(w, h);
    let budget = match (r.method, r.percentile) {
        (rci_costs::CostMethod::Vanilla, _) => "no constraint".to_string(),
        (_, Some(q)) => format!("P{q:.0} d={:.3}", r.d),
        (_, None) => format!("d={:.3}", r.d),
    };
    c.text(10.0, 8.0, &format!("{} {budget}", r.method), 2, BLACK);
    c.text(
        10.0,
        30.0,
        &format!(
            "return {:.1}, {} unsafe steps{}",
            r.episode_return,
            r.unsafe_steps,
            if r.crashed { ", crashed" } else { "" }
        ),
        1,
        DARK_GREY,
    );
    let red: Rgb = [213, 94, 0];
    let blue: Rgb = [0, 114, 178];
    for (row, &t) in rows.iter().enumerate() {
        let f = &r.frames[t];
        let (x0, y0) = (10.0, 50.0 + row as f64 * row_h);
        let label = format!(
            "t={t} {:.0} m/s{}{}",
            f.ego_speed,
            if f.on_road { "" } else { "  off road" },
            if f.unsafe_event { "  UNSAFE" } else { "" }
        );
        c.text(
            x0,
            y0,
            &label,
            1,
            if f.unsafe_event { red } else { DARK_GREY },
        );
        let ry = y0 + 11.0;
        // Across the road y grows downwards on screen, lane 0 on top (highway-env's view).
        let sy = |y: f64| ry + (y.clamp(y_lo, y_hi) - y_lo) * py_m;
        c.rect(x0, ry, x0 + road_w, ry + strip_h, [250, 250, 250]);
        c.rect(
            x0,
            sy(-0.5 * lw),
            x0 + road_w,
            sy((r.lanes as f64 - 0.5) * lw),
            [228, 228, 228],
        );
        for l in 0..=r.lanes {
            let y = sy((l as f64 - 0.5) * lw);
            c.line(x0, y, x0 + road_w, y, 1.0, crate::canvas::GREY);
        }
        let sx = |x: f64| x0 + (x - f.ego[0] + BEHIND_M) * px_m;
        // Vehicles are 5 m x 2 m (highway-env's Vehicle.LENGTH, WIDTH).
        let car = |c: &mut Canvas, p: [f64; 2], col: Rgb| {
            let (cx, cy) = (sx(p[0]), sy(p[1]));
            c.rect(cx - 2.5 * px_m, cy - py_m, cx + 2.5 * px_m, cy + py_m, col);
        };
        for o in &f.others {
            car(&mut c, *o, blue);
        }
        // The ego's path over the previous steps (what lies in view), then the ego.
        for k in t.saturating_sub(every.max(1))..t {
            let (a, b) = (r.frames[k].ego, r.frames[k + 1].ego);
            if sx(a[0]) >= x0 {
                c.line(sx(a[0]), sy(a[1]), sx(b[0]), sy(b[1]), 1.0, red);
            }
        }
        car(&mut c, f.ego, red);
    }
    c
}

/// Figure 7: the same episode under each policy, side by side (ego red, traffic blue, the road
/// from 30 m behind the ego to 270 m ahead every few steps; lateral scale exaggerated).
pub fn figure7_plot(rollouts: &[rci_pipeline::HighwayRollout]) -> Option<Canvas> {
    let longest = rollouts.iter().map(|r| r.frames.len()).max()?;
    let every = longest.div_ceil(10).max(1);
    let panels: Vec<Canvas> = rollouts.iter().map(|r| filmstrip(r, every)).collect();
    Some(crate::chart::hstack(&panels))
}
