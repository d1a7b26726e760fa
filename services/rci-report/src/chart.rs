//! Bar and line charts on [`Canvas`]: axes, round ticks, legend, error bars.

use crate::canvas::{BLACK, Canvas, DARK_GREY, GREY, PALETTE, Rgb, nice_ticks, tick_label};

const LEFT: f64 = 70.0;
const RIGHT: f64 = 20.0;
const TOP: f64 = 50.0;
const BOTTOM: f64 = 60.0;

/// One named series of a bar chart: a value (and optional +- error) per category.
#[derive(Debug, Clone)]
pub struct BarSeries {
    pub name: String,
    pub values: Vec<f64>,
    pub errors: Option<Vec<f64>>,
    /// Per category, the individual values behind the bar (e.g. one per seed), drawn as
    /// dots over it so that a bimodal outcome shows; empty: none.
    pub points: Vec<Vec<f64>>,
}

/// One named line: (x, y) points in x order.
#[derive(Debug, Clone)]
pub struct LineSeries {
    pub name: String,
    pub points: Vec<(f64, f64)>,
}

/// Data-to-pixel mapping of a plot area.
struct Frame {
    x0: f64,
    y0: f64,
    w: f64,
    h: f64,
    lo: f64,
    hi: f64,
}

impl Frame {
    fn y(&self, v: f64) -> f64 {
        self.y0 + self.h - (v - self.lo) / (self.hi - self.lo) * self.h
    }
}

/// The y range of `values` padded to include 0 and a little headroom.
fn y_range(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (0.0f64, 0.0f64);
    for v in values.filter(|v| v.is_finite()) {
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if hi - lo < 1e-12 {
        hi = lo + 1.0;
    }
    let pad = 0.08 * (hi - lo);
    (if lo < 0.0 { lo - pad } else { lo }, hi + pad)
}

fn axes(c: &mut Canvas, title: &str, y_label: &str, lo: f64, hi: f64) -> Frame {
    let f = Frame {
        x0: LEFT,
        y0: TOP,
        w: c.width as f64 - LEFT - RIGHT,
        h: c.height as f64 - TOP - BOTTOM,
        lo,
        hi,
    };
    // Large title when it fits, small otherwise.
    let scale = if Canvas::text_width(title, 2) <= c.width as f64 - LEFT {
        2
    } else {
        1
    };
    c.text(
        LEFT,
        if scale == 2 { 12.0 } else { 18.0 },
        title,
        scale,
        BLACK,
    );
    c.text(4.0, TOP - 16.0, y_label, 1, DARK_GREY);
    for t in nice_ticks(lo, hi, 5) {
        let y = f.y(t);
        c.line(f.x0, y, f.x0 + f.w, y, 1.0, GREY);
        let label = tick_label(t);
        c.text(
            f.x0 - 6.0 - Canvas::text_width(&label, 1),
            y - 4.0,
            &label,
            1,
            BLACK,
        );
    }
    c.line(f.x0, f.y0, f.x0, f.y0 + f.h, 1.0, BLACK);
    let zero = f.y(0.0_f64.clamp(lo, hi));
    c.line(f.x0, zero, f.x0 + f.w, zero, 1.0, BLACK);
    f
}

fn legend(c: &mut Canvas, names: &[&str], y: f64) {
    let mut x = LEFT;
    for (i, n) in names.iter().enumerate() {
        c.rect(x, y, x + 10.0, y + 10.0, PALETTE[i % PALETTE.len()]);
        c.text(x + 14.0, y + 1.0, n, 1, BLACK);
        x += 14.0 + Canvas::text_width(n, 1) + 18.0;
    }
}

/// Grouped bars: one group per category, one bar per series, optional error bars.
pub fn bar_chart(
    title: &str,
    y_label: &str,
    categories: &[String],
    series: &[BarSeries],
    width: usize,
    height: usize,
) -> Canvas {
    let mut c = Canvas::new(width, height);
    let all = series.iter().flat_map(|s| {
        s.values
            .iter()
            .enumerate()
            .map(move |(i, v)| {
                v + s
                    .errors
                    .as_ref()
                    .map_or(0.0, |e| e.get(i).copied().unwrap_or(0.0))
            })
            .chain(s.points.iter().flatten().copied())
    });
    let (lo, hi) = y_range(all);
    let f = axes(&mut c, title, y_label, lo, hi);
    let groups = categories.len().max(1) as f64;
    let gw = f.w / groups;
    let bw = 0.8 * gw / series.len().max(1) as f64;
    for (g, cat) in categories.iter().enumerate() {
        let gx = f.x0 + g as f64 * gw + 0.1 * gw;
        for (k, s) in series.iter().enumerate() {
            let Some(&v) = s.values.get(g) else { continue };
            if !v.is_finite() {
                continue;
            }
            let x = gx + k as f64 * bw;
            c.rect(
                x + 1.0,
                f.y(0.0),
                x + bw - 1.0,
                f.y(v),
                PALETTE[k % PALETTE.len()],
            );
            if let Some(e) = s
                .errors
                .as_ref()
                .and_then(|e| e.get(g))
                .filter(|e| **e > 0.0)
            {
                let cx = x + bw / 2.0;
                c.line(cx, f.y(v - e), cx, f.y(v + e), 1.0, BLACK);
                c.line(cx - 3.0, f.y(v + e), cx + 3.0, f.y(v + e), 1.0, BLACK);
                c.line(cx - 3.0, f.y(v - e), cx + 3.0, f.y(v - e), 1.0, BLACK);
            }
            // One dot per value, spread across the bar so that equal values stay visible.
            if let Some(pts) = s.points.get(g) {
                let n = pts.len().max(1) as f64;
                for (j, &p) in pts.iter().enumerate().filter(|(_, p)| p.is_finite()) {
                    let cx = x + bw * (0.2 + 0.6 * (j as f64 + 0.5) / n);
                    let cy = f.y(p);
                    c.rect(cx - 2.5, cy - 2.5, cx + 2.5, cy + 2.5, BLACK);
                }
            }
        }
        // Labels wider than their group alternate between two rows so that they stay legible.
        let widest = categories
            .iter()
            .map(|c| Canvas::text_width(c, 1))
            .fold(0.0, f64::max);
        let row = if widest + 4.0 > gw && g % 2 == 1 {
            10.0
        } else {
            0.0
        };
        c.text_centered(
            f.x0 + (g as f64 + 0.5) * gw,
            f.y0 + f.h + 8.0 + row,
            cat,
            1,
            BLACK,
        );
    }
    if series.len() > 1 {
        let names: Vec<&str> = series.iter().map(|s| s.name.as_str()).collect();
        legend(&mut c, &names, height as f64 - 22.0);
    }
    c
}

/// Lines with point markers; x from the data.
pub fn line_chart(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[LineSeries],
    width: usize,
    height: usize,
) -> Canvas {
    let mut c = Canvas::new(width, height);
    let (lo, hi) = y_range(series.iter().flat_map(|s| s.points.iter().map(|p| p.1)));
    let f = axes(&mut c, title, y_label, lo, hi);
    let xs = series.iter().flat_map(|s| s.points.iter().map(|p| p.0));
    let (xmin, xmax) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    });
    let (xmin, xmax) = if xmax > xmin {
        (xmin, xmax)
    } else {
        (xmin - 0.5, xmin + 0.5)
    };
    let px = |x: f64| f.x0 + (x - xmin) / (xmax - xmin) * f.w;
    for t in nice_ticks(xmin, xmax, 6) {
        let label = tick_label(t);
        c.line(px(t), f.y0 + f.h, px(t), f.y0 + f.h + 4.0, 1.0, BLACK);
        c.text_centered(px(t), f.y0 + f.h + 8.0, &label, 1, BLACK);
    }
    c.text_centered(f.x0 + f.w / 2.0, f.y0 + f.h + 22.0, x_label, 1, DARK_GREY);
    for (k, s) in series.iter().enumerate() {
        let col: Rgb = PALETTE[k % PALETTE.len()];
        for w in s.points.windows(2) {
            c.line(px(w[0].0), f.y(w[0].1), px(w[1].0), f.y(w[1].1), 2.0, col);
        }
        for &(x, y) in &s.points {
            c.rect(px(x) - 2.0, f.y(y) - 2.0, px(x) + 2.0, f.y(y) + 2.0, col);
        }
    }
    let names: Vec<&str> = series.iter().map(|s| s.name.as_str()).collect();
    legend(&mut c, &names, height as f64 - 14.0);
    c
}

/// Canvases side by side (top-aligned, white fill).
pub fn hstack(parts: &[Canvas]) -> Canvas {
    let w = parts.iter().map(|p| p.width).sum();
    let h = parts.iter().map(|p| p.height).max().unwrap_or(0);
    let mut out = Canvas::new(w, h);
    let mut x0 = 0;
    for p in parts {
        out.blit(p, x0, 0);
        x0 += p.width;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bars_reach_their_values() {
        let s = vec![BarSeries {
            name: "a".into(),
            values: vec![1.0, 2.0],
            errors: Some(vec![0.1, 0.2]),
            points: Vec::new(),
        }];
        let c = bar_chart("t", "y", &["x".into(), "z".into()], &s, 300, 200);
        // The taller bar's colour appears higher up than the shorter one's.
        let top = |x0: usize, x1: usize| {
            (0..c.height).find(|&y| (x0..x1).any(|x| c.pixel(x, y) == PALETTE[0]))
        };
        let mid = LEFT as usize + (300 - LEFT as usize - RIGHT as usize) / 2;
        let (a, b) = (top(LEFT as usize, mid).unwrap(), top(mid, 300).unwrap());
        assert!(b < a, "bar 2 top {b} should be above bar 1 top {a}");
    }

    #[test]
    fn lines_draw_every_series() {
        let s = vec![
            LineSeries {
                name: "a".into(),
                points: vec![(0.0, 0.0), (1.0, 1.0)],
            },
            LineSeries {
                name: "b".into(),
                points: vec![(0.0, 1.0), (1.0, 0.0)],
            },
        ];
        let c = line_chart("t", "x", "y", &s, 300, 200);
        for col in &PALETTE[..2] {
            let n = (0..c.height)
                .flat_map(|y| (0..c.width).map(move |x| (x, y)))
                .filter(|&(x, y)| c.pixel(x, y) == *col)
                .count();
            assert!(n > 100, "series colour {col:?} drawn on {n} pixels");
        }
    }
}
