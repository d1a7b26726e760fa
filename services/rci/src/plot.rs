//! Small dependency-free SVG charts for reports (a browser or any image viewer shows them).

use std::fmt::Write as _;

/// A grouped bar chart: one bar group per x label, one colour per series.
pub fn bar_chart_svg(
    title: &str,
    x_label: &str,
    y_label: &str,
    x: &[String],
    series: &[(String, Vec<f64>)],
) -> String {
    const W: f64 = 760.0;
    const H: f64 = 360.0;
    const L: f64 = 60.0;
    const R: f64 = 20.0;
    const T: f64 = 40.0;
    const B: f64 = 50.0;
    const COLOURS: [&str; 6] = [
        "#4c72b0", "#dd8452", "#55a868", "#c44e52", "#8172b3", "#937860",
    ];
    let y_max = series
        .iter()
        .flat_map(|(_, v)| v.iter().copied())
        .fold(0.0f64, f64::max)
        .max(1e-9);
    let (pw, ph) = (W - L - R, H - T - B);
    let group = pw / x.len().max(1) as f64;
    let bar = group * 0.8 / series.len().max(1) as f64;
    let mut s = String::new();
    let _ = write!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{W}" height="{H}" font-family="sans-serif" font-size="12"><rect width="100%" height="100%" fill="white"/><text x="{}" y="22" text-anchor="middle" font-size="15">{}</text>"#,
        W / 2.0,
        escape(title)
    );
    for k in 0..=4 {
        let v = y_max * k as f64 / 4.0;
        let y = T + ph - ph * k as f64 / 4.0;
        let _ = write!(
            s,
            r##"<line x1="{L}" x2="{}" y1="{y}" y2="{y}" stroke="#ddd"/><text x="{}" y="{}" text-anchor="end">{}</text>"##,
            W - R,
            L - 6.0,
            y + 4.0,
            trim(v)
        );
    }
    for (si, (_, values)) in series.iter().enumerate() {
        for (xi, &v) in values.iter().enumerate() {
            let h = ph * v / y_max;
            let bx = L + group * xi as f64 + group * 0.1 + bar * si as f64;
            let _ = write!(
                s,
                r#"<rect x="{bx:.1}" y="{:.1}" width="{:.1}" height="{h:.1}" fill="{}"/>"#,
                T + ph - h,
                bar.max(0.5),
                COLOURS[si % COLOURS.len()]
            );
        }
    }
    let every = (x.len() / 20).max(1);
    for (xi, label) in x.iter().enumerate().step_by(every) {
        let cx = L + group * (xi as f64 + 0.5);
        let _ = write!(
            s,
            r#"<text x="{cx:.1}" y="{}" text-anchor="middle">{}</text>"#,
            T + ph + 16.0,
            escape(label)
        );
    }
    let _ = write!(
        s,
        r##"<line x1="{L}" x2="{L}" y1="{T}" y2="{}" stroke="#333"/><line x1="{L}" x2="{}" y1="{}" y2="{}" stroke="#333"/><text x="{}" y="{}" text-anchor="middle">{}</text><text x="16" y="{}" text-anchor="middle" transform="rotate(-90 16 {})">{}</text>"##,
        T + ph,
        W - R,
        T + ph,
        T + ph,
        L + pw / 2.0,
        H - 12.0,
        escape(x_label),
        T + ph / 2.0,
        T + ph / 2.0,
        escape(y_label)
    );
    for (si, (name, _)) in series.iter().enumerate() {
        let lx = W - R - 120.0;
        let ly = T + 8.0 + 16.0 * si as f64;
        let _ = write!(
            s,
            r#"<rect x="{lx}" y="{}" width="10" height="10" fill="{}"/><text x="{}" y="{}">{}</text>"#,
            ly - 9.0,
            COLOURS[si % COLOURS.len()],
            lx + 14.0,
            ly,
            escape(name)
        );
    }
    s.push_str("</svg>\n");
    s
}

fn trim(v: f64) -> String {
    if v >= 10.0 || v == 0.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn draws_one_bar_per_value_and_a_legend() {
        let x: Vec<String> = (0..5).map(|i| i.to_string()).collect();
        let svg = bar_chart_svg(
            "t*",
            "step",
            "episodes",
            &x,
            &[
                ("a".into(), vec![1.0, 2.0, 0.0, 4.0, 1.0]),
                ("b&c".into(), vec![0.0; 5]),
            ],
        );
        assert!(svg.starts_with("<svg") && svg.ends_with("</svg>\n"));
        assert_eq!(
            svg.matches("<rect").count(),
            1 + 10 + 2,
            "background, bars, legend swatches"
        );
        assert!(svg.contains("b&amp;c"));
    }
}
