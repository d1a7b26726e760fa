//! A tiny RGB raster with lines, rectangles and 8x8 bitmap text, encoded as PNG.
//!
//! Why not a plotting crate: plotters' bitmap text needs a TrueType font from the system or
//! the repo, and the charts here are a handful of bars and lines. An embedded bitmap font
//! renders the same on every machine, container and CI runner.

use std::io::BufWriter;
use std::path::Path;

use font8x8::UnicodeFonts;

pub type Rgb = [u8; 3];

pub const WHITE: Rgb = [255, 255, 255];
pub const BLACK: Rgb = [20, 20, 20];
pub const GREY: Rgb = [200, 200, 200];
pub const DARK_GREY: Rgb = [110, 110, 110];

/// Colour-blind-safe palette (Okabe-Ito), one colour per series.
pub const PALETTE: [Rgb; 8] = [
    [0, 114, 178],
    [230, 159, 0],
    [0, 158, 115],
    [204, 121, 167],
    [213, 94, 0],
    [86, 180, 233],
    [240, 228, 66],
    [0, 0, 0],
];

#[derive(Debug, Clone)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    px: Vec<Rgb>,
}

impl Canvas {
    pub fn new(width: usize, height: usize) -> Self {
        Self {
            width,
            height,
            px: vec![WHITE; width * height],
        }
    }

    pub fn pixel(&self, x: usize, y: usize) -> Rgb {
        self.px[y * self.width + x]
    }

    fn put(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height {
            self.px[y as usize * self.width + x as usize] = c;
        }
    }

    /// Filled rectangle with corners (x0, y0) and (x1, y1), in any order.
    pub fn rect(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, c: Rgb) {
        let (xa, xb) = (x0.min(x1).round() as i64, x0.max(x1).round() as i64);
        let (ya, yb) = (y0.min(y1).round() as i64, y0.max(y1).round() as i64);
        for y in ya..=yb {
            for x in xa..=xb {
                self.put(x, y, c);
            }
        }
    }

    /// Line of `width` pixels (a square brush stamped along the segment).
    pub fn line(&mut self, x0: f64, y0: f64, x1: f64, y1: f64, width: f64, c: Rgb) {
        let steps = ((x1 - x0).abs().max((y1 - y0).abs()).ceil() as usize).max(1);
        let r = (width / 2.0).max(0.5);
        for i in 0..=steps {
            let t = i as f64 / steps as f64;
            let (x, y) = (x0 + t * (x1 - x0), y0 + t * (y1 - y0));
            self.rect(x - r + 0.5, y - r + 0.5, x + r - 0.5, y + r - 0.5, c);
        }
    }

    /// Text with its top-left corner at (x, y); each glyph is 8x8 pixels times `scale`.
    pub fn text(&mut self, x: f64, y: f64, s: &str, scale: usize, c: Rgb) {
        let (x, y) = (x.round() as i64, y.round() as i64);
        for (i, ch) in s.chars().enumerate() {
            let glyph = font8x8::BASIC_FONTS
                .get(ch)
                .or_else(|| font8x8::BASIC_FONTS.get('?'))
                .unwrap_or([0; 8]);
            let gx = x + (i * 8 * scale) as i64;
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits & (1 << col) != 0 {
                        for dy in 0..scale {
                            for dx in 0..scale {
                                self.put(
                                    gx + (col * scale + dx) as i64,
                                    y + (row * scale + dy) as i64,
                                    c,
                                );
                            }
                        }
                    }
                }
            }
        }
    }

    /// Pixel width of `s` at `scale`.
    pub fn text_width(s: &str, scale: usize) -> f64 {
        (s.chars().count() * 8 * scale) as f64
    }

    /// Text centred horizontally on `cx`.
    pub fn text_centered(&mut self, cx: f64, y: f64, s: &str, scale: usize, c: Rgb) {
        self.text(cx - Self::text_width(s, scale) / 2.0, y, s, scale, c);
    }

    /// Copy `other` with its top-left corner at (x0, y0), clipped to this canvas.
    pub fn blit(&mut self, other: &Canvas, x0: usize, y0: usize) {
        for y in 0..other.height.min(self.height.saturating_sub(y0)) {
            for x in 0..other.width.min(self.width.saturating_sub(x0)) {
                self.px[(y0 + y) * self.width + x0 + x] = other.pixel(x, y);
            }
        }
    }

    /// Encode as an 8-bit RGB PNG.
    pub fn write_png(&self, path: &Path) -> std::io::Result<()> {
        let file = std::fs::File::create(path)?;
        let mut enc =
            png::Encoder::new(BufWriter::new(file), self.width as u32, self.height as u32);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().map_err(std::io::Error::other)?;
        let bytes: Vec<u8> = self.px.iter().flatten().copied().collect();
        w.write_image_data(&bytes).map_err(std::io::Error::other)?;
        w.finish().map_err(std::io::Error::other)?;
        Ok(())
    }
}

/// Round tick positions covering [lo, hi]: steps of 1, 2 or 5 times a power of ten.
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    if !(lo.is_finite() && hi.is_finite()) || hi <= lo {
        return vec![lo];
    }
    let raw = (hi - lo) / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let start = (lo / step).ceil() as i64;
    let end = (hi / step).floor() as i64;
    (start..=end).map(|i| i as f64 * step).collect()
}

/// A tick label without float noise.
pub fn tick_label(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if a >= 10_000.0 {
        format!("{:.0}k", v / 1000.0)
    } else if a >= 10.0 {
        format!("{v:.0}")
    } else if a >= 1.0 {
        let s = format!("{v:.1}");
        s.trim_end_matches(".0").to_string()
    } else {
        let s = format!("{v:.4}");
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(
            nice_ticks(0.0, 1.0, 5),
            vec![0.0, 0.2, 0.4, 0.6000000000000001, 0.8, 1.0]
        );
        let t = nice_ticks(-7.3, 42.0, 5);
        assert_eq!(t, vec![0.0, 10.0, 20.0, 30.0, 40.0]);
        assert_eq!(nice_ticks(3.0, 3.0, 5), vec![3.0]);
        assert_eq!(tick_label(0.6000000000000001), "0.6");
        assert_eq!(tick_label(20.0), "20");
        assert_eq!(tick_label(2.5), "2.5");
        assert_eq!(tick_label(12_000.0), "12k");
        assert_eq!(tick_label(0.0025), "0.0025");
        assert_eq!(tick_label(-0.5), "-0.5");
    }

    #[test]
    fn text_and_lines_touch_pixels_and_png_decodes() {
        let mut c = Canvas::new(64, 32);
        c.text(0.0, 0.0, "A", 1, BLACK);
        assert!((0..8).any(|y| (0..8).any(|x| c.pixel(x, y) == BLACK)));
        c.line(0.0, 20.0, 63.0, 20.0, 2.0, PALETTE[0]);
        assert_eq!(c.pixel(30, 20), PALETTE[0]);
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.png");
        c.write_png(&p).unwrap();
        let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&p).unwrap()));
        let r = dec.read_info().unwrap();
        assert_eq!((r.info().width, r.info().height), (64, 32));
    }
}
