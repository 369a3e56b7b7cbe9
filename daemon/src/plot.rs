//! Headless plots as PNG: a small RGB canvas with lines, filled rectangles and a built-in 5x7 pixel
//! font, so reports need no system fonts (a fresh Debian box has none that Rust crates find).
//!
//! Used by the calibration report (per-camera residual bars, coverage maps); kept general: bar charts
//! and heat maps are built from the primitives here.

use std::path::Path;

/// An RGB colour.
pub type Rgb = [u8; 3];

/// White.
pub const WHITE: Rgb = [255, 255, 255];
/// Black.
pub const BLACK: Rgb = [0, 0, 0];
/// Grid grey.
pub const GREY: Rgb = [200, 200, 200];
/// Bars.
pub const BLUE: Rgb = [52, 101, 164];
/// Warnings.
pub const RED: Rgb = [204, 0, 0];

/// An RGB raster, row-major, origin top-left.
#[derive(Debug, Clone)]
pub struct Canvas {
    /// Width, px.
    pub width: u32,
    /// Height, px.
    pub height: u32,
    data: Vec<u8>,
}

impl Canvas {
    /// A canvas filled with `background`.
    pub fn new(width: u32, height: u32, background: Rgb) -> Canvas {
        let mut data = Vec::with_capacity(width as usize * height as usize * 3);
        for _ in 0..width as usize * height as usize {
            data.extend_from_slice(&background);
        }
        Canvas { width, height, data }
    }

    /// Set one pixel (ignored outside the canvas).
    pub fn put(&mut self, x: i64, y: i64, c: Rgb) {
        if x >= 0 && y >= 0 && (x as u32) < self.width && (y as u32) < self.height {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            self.data[i..i + 3].copy_from_slice(&c);
        }
    }

    /// The colour of one pixel (`None` outside the canvas).
    pub fn get(&self, x: u32, y: u32) -> Option<Rgb> {
        if x < self.width && y < self.height {
            let i = (y as usize * self.width as usize + x as usize) * 3;
            Some([self.data[i], self.data[i + 1], self.data[i + 2]])
        } else {
            None
        }
    }

    /// Fill the rectangle `[x0, x1) x [y0, y1)`.
    pub fn fill_rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        for y in y0.min(y1)..y0.max(y1) {
            for x in x0.min(x1)..x0.max(x1) {
                self.put(x, y, c);
            }
        }
    }

    /// The outline of a rectangle.
    pub fn rect(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        self.line(x0, y0, x1, y0, c);
        self.line(x1, y0, x1, y1, c);
        self.line(x1, y1, x0, y1, c);
        self.line(x0, y1, x0, y0, c);
    }

    /// A one-pixel line (Bresenham).
    pub fn line(&mut self, x0: i64, y0: i64, x1: i64, y1: i64, c: Rgb) {
        let (dx, dy) = ((x1 - x0).abs(), -(y1 - y0).abs());
        let (sx, sy) = (if x0 < x1 { 1 } else { -1 }, if y0 < y1 { 1 } else { -1 });
        let (mut x, mut y, mut err) = (x0, y0, dx + dy);
        loop {
            self.put(x, y, c);
            if x == x1 && y == y1 {
                break;
            }
            let e2 = 2 * err;
            if e2 >= dy {
                err += dy;
                x += sx;
            }
            if e2 <= dx {
                err += dx;
                y += sy;
            }
        }
    }

    /// Text in the built-in 5x7 font at `scale` (1 = 6 px per character), top-left at `(x, y)`.
    /// Lower case is drawn as upper case; characters without a glyph as a box.
    pub fn text(&mut self, x: i64, y: i64, s: &str, scale: i64, c: Rgb) {
        for (k, ch) in s.chars().enumerate() {
            let g = glyph(ch);
            let ox = x + k as i64 * 6 * scale;
            for (row, bits) in g.iter().enumerate() {
                for col in 0..5 {
                    if bits & (0x10 >> col) != 0 {
                        self.fill_rect(
                            ox + col * scale,
                            y + row as i64 * scale,
                            ox + (col + 1) * scale,
                            y + (row as i64 + 1) * scale,
                            c,
                        );
                    }
                }
            }
        }
    }

    /// Width of `s` in pixels at `scale`.
    pub fn text_width(s: &str, scale: i64) -> i64 {
        s.chars().count() as i64 * 6 * scale
    }

    /// Encode as PNG.
    pub fn to_png(&self) -> Result<Vec<u8>, String> {
        let mut out = Vec::new();
        let enc = image::codecs::png::PngEncoder::new(&mut out);
        image::ImageEncoder::write_image(enc, &self.data, self.width, self.height, image::ExtendedColorType::Rgb8)
            .map_err(|e| e.to_string())?;
        Ok(out)
    }

    /// Write as a PNG file.
    pub fn save_png(&self, path: &Path) -> Result<(), String> {
        let bytes = self.to_png()?;
        std::fs::write(path, bytes).map_err(|e| format!("cannot write {}: {e}", path.display()))
    }
}

/// A colour from a blue-to-red ramp for `t` in 0..=1 (white at 0: "nothing here").
pub fn heat(t: f64) -> Rgb {
    if t <= 0.0 {
        return WHITE;
    }
    let t = t.clamp(0.0, 1.0);
    let lerp = |a: f64, b: f64, s: f64| (a + (b - a) * s).round() as u8;
    if t < 0.5 {
        let s = t / 0.5;
        [lerp(198.0, 65.0, s), lerp(219.0, 171.0, s), lerp(239.0, 93.0, s)]
    } else {
        let s = (t - 0.5) / 0.5;
        [lerp(65.0, 0.0, s), lerp(171.0, 104.0, s), lerp(93.0, 55.0, s)]
    }
}

/// A vertical bar chart: one bar per label, a y axis from 0 to the largest value (or `y_max`),
/// gridlines with their values, the value over each bar, and bars above `warn_above` in red.
pub fn bar_chart(
    canvas: &mut Canvas,
    area: (i64, i64, i64, i64),
    title: &str,
    labels: &[String],
    values: &[f64],
    warn_above: Option<f64>,
) {
    let (x0, y0, x1, y1) = area;
    canvas.text(x0, y0, title, 2, BLACK);
    let (px0, py0, px1, py1) = (x0 + 60, y0 + 30, x1 - 10, y1 - 30);
    let vmax = values.iter().copied().filter(|v| v.is_finite()).fold(0.0f64, f64::max);
    let top = nice_ceiling(vmax.max(1e-9));
    for k in 0..=4 {
        let v = top * k as f64 / 4.0;
        let y = py1 - ((py1 - py0) as f64 * k as f64 / 4.0) as i64;
        canvas.line(px0, y, px1, y, GREY);
        let s = format_value(v);
        canvas.text(px0 - 6 - Canvas::text_width(&s, 1), y - 3, &s, 1, BLACK);
    }
    canvas.line(px0, py0, px0, py1, BLACK);
    canvas.line(px0, py1, px1, py1, BLACK);
    let n = values.len().max(1) as i64;
    let slot = (px1 - px0) / n;
    for (i, (label, &v)) in labels.iter().zip(values).enumerate() {
        let bx = px0 + i as i64 * slot + slot / 5;
        let bw = (slot * 3 / 5).max(1);
        let h = if v.is_finite() { ((py1 - py0) as f64 * (v / top)).round() as i64 } else { 0 };
        let colour = if warn_above.is_some_and(|w| v > w) { RED } else { BLUE };
        canvas.fill_rect(bx, py1 - h, bx + bw, py1, colour);
        let s = format_value(v);
        canvas.text(bx + bw / 2 - Canvas::text_width(&s, 1) / 2, py1 - h - 10, &s, 1, BLACK);
        canvas.text(bx + bw / 2 - Canvas::text_width(label, 1) / 2, py1 + 6, label, 1, BLACK);
    }
}

/// A heat map of `cells` (row-major, `cols` wide) scaled to its largest value, framed, with a title.
pub fn heat_map(canvas: &mut Canvas, area: (i64, i64, i64, i64), title: &str, cells: &[f64], cols: usize) {
    let (x0, y0, x1, y1) = area;
    canvas.text(x0, y0, title, 1, BLACK);
    let (gx0, gy0, gx1, gy1) = (x0, y0 + 12, x1, y1);
    let rows = cells.len().div_ceil(cols.max(1));
    let vmax = cells.iter().copied().fold(0.0f64, f64::max);
    for (i, &v) in cells.iter().enumerate() {
        let (r, c) = ((i / cols) as i64, (i % cols) as i64);
        let cx0 = gx0 + (gx1 - gx0) * c / cols as i64;
        let cx1 = gx0 + (gx1 - gx0) * (c + 1) / cols as i64;
        let cy0 = gy0 + (gy1 - gy0) * r / rows as i64;
        let cy1 = gy0 + (gy1 - gy0) * (r + 1) / rows as i64;
        canvas.fill_rect(cx0, cy0, cx1, cy1, heat(if vmax > 0.0 { v / vmax } else { 0.0 }));
    }
    canvas.rect(gx0, gy0, gx1, gy1, BLACK);
}

/// The smallest of 1, 2, 2.5, 5 x 10^k at or above `v`.
fn nice_ceiling(v: f64) -> f64 {
    let p = 10f64.powf(v.log10().floor());
    for m in [1.0, 2.0, 2.5, 5.0, 10.0] {
        if m * p >= v * (1.0 - 1e-12) {
            return m * p;
        }
    }
    10.0 * p
}

fn format_value(v: f64) -> String {
    if !v.is_finite() {
        "-".into()
    } else if v == 0.0 {
        "0".into()
    } else if v.abs() >= 100.0 {
        format!("{v:.0}")
    } else if v.abs() >= 10.0 {
        format!("{v:.1}")
    } else if v.abs() >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

/// The 5x7 glyph of a character: 7 rows, bit 4 = leftmost column.
fn glyph(c: char) -> [u8; 7] {
    match c.to_ascii_uppercase() {
        ' ' => [0; 7],
        '0' => [0x0E, 0x11, 0x13, 0x15, 0x19, 0x11, 0x0E],
        '1' => [0x04, 0x0C, 0x04, 0x04, 0x04, 0x04, 0x0E],
        '2' => [0x0E, 0x11, 0x01, 0x02, 0x04, 0x08, 0x1F],
        '3' => [0x1F, 0x02, 0x04, 0x02, 0x01, 0x11, 0x0E],
        '4' => [0x02, 0x06, 0x0A, 0x12, 0x1F, 0x02, 0x02],
        '5' => [0x1F, 0x10, 0x1E, 0x01, 0x01, 0x11, 0x0E],
        '6' => [0x06, 0x08, 0x10, 0x1E, 0x11, 0x11, 0x0E],
        '7' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x08, 0x08],
        '8' => [0x0E, 0x11, 0x11, 0x0E, 0x11, 0x11, 0x0E],
        '9' => [0x0E, 0x11, 0x11, 0x0F, 0x01, 0x02, 0x0C],
        'A' => [0x0E, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'B' => [0x1E, 0x11, 0x11, 0x1E, 0x11, 0x11, 0x1E],
        'C' => [0x0E, 0x11, 0x10, 0x10, 0x10, 0x11, 0x0E],
        'D' => [0x1C, 0x12, 0x11, 0x11, 0x11, 0x12, 0x1C],
        'E' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x1F],
        'F' => [0x1F, 0x10, 0x10, 0x1E, 0x10, 0x10, 0x10],
        'G' => [0x0E, 0x11, 0x10, 0x17, 0x11, 0x11, 0x0F],
        'H' => [0x11, 0x11, 0x11, 0x1F, 0x11, 0x11, 0x11],
        'I' => [0x0E, 0x04, 0x04, 0x04, 0x04, 0x04, 0x0E],
        'J' => [0x07, 0x02, 0x02, 0x02, 0x02, 0x12, 0x0C],
        'K' => [0x11, 0x12, 0x14, 0x18, 0x14, 0x12, 0x11],
        'L' => [0x10, 0x10, 0x10, 0x10, 0x10, 0x10, 0x1F],
        'M' => [0x11, 0x1B, 0x15, 0x15, 0x11, 0x11, 0x11],
        'N' => [0x11, 0x11, 0x19, 0x15, 0x13, 0x11, 0x11],
        'O' => [0x0E, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'P' => [0x1E, 0x11, 0x11, 0x1E, 0x10, 0x10, 0x10],
        'Q' => [0x0E, 0x11, 0x11, 0x11, 0x15, 0x12, 0x0D],
        'R' => [0x1E, 0x11, 0x11, 0x1E, 0x14, 0x12, 0x11],
        'S' => [0x0F, 0x10, 0x10, 0x0E, 0x01, 0x01, 0x1E],
        'T' => [0x1F, 0x04, 0x04, 0x04, 0x04, 0x04, 0x04],
        'U' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x11, 0x0E],
        'V' => [0x11, 0x11, 0x11, 0x11, 0x11, 0x0A, 0x04],
        'W' => [0x11, 0x11, 0x11, 0x15, 0x15, 0x15, 0x0A],
        'X' => [0x11, 0x11, 0x0A, 0x04, 0x0A, 0x11, 0x11],
        'Y' => [0x11, 0x11, 0x11, 0x0A, 0x04, 0x04, 0x04],
        'Z' => [0x1F, 0x01, 0x02, 0x04, 0x08, 0x10, 0x1F],
        '.' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x0C, 0x0C],
        ',' => [0x00, 0x00, 0x00, 0x00, 0x0C, 0x04, 0x08],
        ':' => [0x00, 0x0C, 0x0C, 0x00, 0x0C, 0x0C, 0x00],
        '-' => [0x00, 0x00, 0x00, 0x1F, 0x00, 0x00, 0x00],
        '+' => [0x00, 0x04, 0x04, 0x1F, 0x04, 0x04, 0x00],
        '/' => [0x00, 0x01, 0x02, 0x04, 0x08, 0x10, 0x00],
        '(' => [0x02, 0x04, 0x08, 0x08, 0x08, 0x04, 0x02],
        ')' => [0x08, 0x04, 0x02, 0x02, 0x02, 0x04, 0x08],
        '%' => [0x18, 0x19, 0x02, 0x04, 0x08, 0x13, 0x03],
        '=' => [0x00, 0x00, 0x1F, 0x00, 0x1F, 0x00, 0x00],
        '_' => [0x00, 0x00, 0x00, 0x00, 0x00, 0x00, 0x1F],
        '<' => [0x02, 0x04, 0x08, 0x10, 0x08, 0x04, 0x02],
        '>' => [0x08, 0x04, 0x02, 0x01, 0x02, 0x04, 0x08],
        _ => [0x1F, 0x11, 0x11, 0x11, 0x11, 0x11, 0x1F],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A bar chart puts a bar of the right height in the right colour, and the PNG decodes back to the
    /// same pixels.
    #[test]
    fn bars_and_png_round_trip() {
        let mut c = Canvas::new(400, 300, WHITE);
        bar_chart(&mut c, (0, 0, 400, 300), "RMS PX", &["CAM0".into(), "CAM1".into()], &[0.5, 1.0], Some(0.8));
        // Plot area y from 30 to 270; top = 1.0, so the 0.5 bar reaches y = 150 and the 1.0 bar y = 30.
        let (slot, px0) = ((390 - 60) / 2, 60);
        let bar0 = px0 + slot / 5 + 2;
        let bar1 = px0 + slot + slot / 5 + 2;
        assert_eq!(c.get(bar0 as u32, 200), Some(BLUE));
        assert_eq!(c.get(bar0 as u32, 140), Some(WHITE));
        assert_eq!(c.get(bar1 as u32, 100), Some(RED), "above the warning line");
        let png = c.to_png().unwrap();
        let back = image::load_from_memory(&png).unwrap().to_rgb8();
        assert_eq!(back.get_pixel(bar1 as u32, 100).0, RED);
        assert_eq!((back.width(), back.height()), (400, 300));
    }

    #[test]
    fn nice_ceilings() {
        assert!((nice_ceiling(0.73) - 1.0).abs() < 1e-12);
        assert!((nice_ceiling(1.7) - 2.0).abs() < 1e-12);
        assert!((nice_ceiling(2.2) - 2.5).abs() < 1e-12);
        assert!((nice_ceiling(38.0) - 50.0).abs() < 1e-12);
    }
}
