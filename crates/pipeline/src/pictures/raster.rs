//! A PNG rendering of one registration that needs no 3D viewer: the pair as given and as
//! registered, seen from the target's broadest side, with titles, a legend and the figures
//! written on it (font8x8's public-domain bitmap glyphs). The two clouds are drawn point by
//! point in turn, so neither hides the other: where they agree the colours mix, and a wrong
//! result shows as areas of one colour, however the source covers the target.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// Source blue and target yellow, as in the paper's figures.
pub const SOURCE_RGB: [u8; 3] = [40, 100, 220];
pub const TARGET_RGB: [u8; 3] = [235, 185, 20];
/// The colour of text that warns.
const ALARM_RGB: [u8; 3] = [200, 30, 40];
const TEXT_RGB: [u8; 3] = [30, 30, 30];

/// A colour from dark purple (0) through teal to yellow (1).
pub fn weight_colour(w: f64) -> [u8; 3] {
    const STOPS: [[f64; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let x = w.clamp(0.0, 1.0) * 4.0;
    let (k, f) = ((x.floor() as usize).min(3), x - x.floor().min(3.0));
    std::array::from_fn(|c| (STOPS[k][c] + (STOPS[k + 1][c] - STOPS[k][c]) * f).round() as u8)
}

/// The two main axes of `points` (PCA), to look at a cloud from its broadest side.
fn view_axes(points: &[[f32; 3]]) -> (Vector3<f64>, Vector3<f64>, Vector3<f64>) {
    let n = points.len().max(1) as f64;
    let c = points.iter().fold(Vector3::zeros(), |a, p| {
        a + Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
    }) / n;
    let mut cov = Matrix3::zeros();
    for p in points {
        let d = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - c;
        cov += d * d.transpose();
    }
    let e = SymmetricEigen::new(cov / n);
    let mut order = [0, 1, 2];
    order.sort_by(|&a, &b| e.eigenvalues[b].total_cmp(&e.eigenvalues[a]));
    (
        c,
        e.eigenvectors.column(order[0]).into(),
        e.eigenvectors.column(order[1]).into(),
    )
}

/// An RGB raster.
struct Canvas {
    w: usize,
    h: usize,
    rgb: Vec<u8>,
}

impl Canvas {
    fn dot(&mut self, x: f64, y: f64, r: i64, c: [u8; 3]) {
        for dy in -r..=r {
            for dx in -r..=r {
                let (px, py) = (x.round() as i64 + dx, y.round() as i64 + dy);
                if px >= 0 && py >= 0 && (px as usize) < self.w && (py as usize) < self.h {
                    let i = 3 * (py as usize * self.w + px as usize);
                    self.rgb[i..i + 3].copy_from_slice(&c);
                }
            }
        }
    }

    /// `text` with its top left at `(x, y)`, 8x8 glyphs scaled by `scale`; characters the font
    /// lacks are left blank.
    fn text(&mut self, x: usize, y: usize, text: &str, scale: usize, c: [u8; 3]) {
        use font8x8::UnicodeFonts;
        for (k, ch) in text.chars().enumerate() {
            let Some(glyph) = font8x8::BASIC_FONTS.get(ch) else {
                continue;
            };
            for (row, bits) in glyph.iter().enumerate() {
                for col in 0..8 {
                    if bits >> col & 1 == 1 {
                        for s in 0..scale * scale {
                            let px = x + (8 * k + col) * scale + s % scale;
                            let py = y + row * scale + s / scale;
                            self.dot(px as f64, py as f64, 0, c);
                        }
                    }
                }
            }
        }
    }
}

/// Points drawn in one colour as squares of half-width `radius` pixels (0: single pixels).
pub struct Layer<'a> {
    pub points: &'a [[f32; 3]],
    pub colour: [u8; 3],
    pub radius: i64,
}

impl<'a> Layer<'a> {
    pub fn new(points: &'a [[f32; 3]], colour: [u8; 3]) -> Self {
        Layer {
            points,
            colour,
            radius: 0,
        }
    }
}

/// What one panel of a rendering shows.
pub struct Panel<'a> {
    /// Drawn in turn, one point of each layer after the other (the last one alternating), so
    /// none hides another.
    pub layers: Vec<Layer<'a>>,
    /// Points drawn on top, each with its own colour.
    pub marks: Vec<([f32; 3], [u8; 3])>,
    /// The panel's title, at its top.
    pub title: String,
}

/// Lines of text under the panels, each with its colour.
pub type Notes = Vec<(String, [u8; 3])>;

/// Panels side by side (each `size` pixels square, same projection and scale: the target's
/// broadest view) with `notes` at the bottom, as PNG bytes.
pub fn render_png(panels: &[Panel<'_>], reference: &[[f32; 3]], size: usize, notes: &Notes) -> Result<Vec<u8>, String> {
    let (c, e1, e2) = view_axes(reference);
    let project = |p: &[f32; 3]| {
        let d = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - c;
        (d.dot(&e1), d.dot(&e2))
    };
    let mut extent = 1e-9f64;
    for panel in panels {
        for l in &panel.layers {
            for p in l.points {
                let (u, v) = project(p);
                extent = extent.max(u.abs()).max(v.abs());
            }
        }
    }
    // The drawing keeps clear of the title above and the notes below.
    let text_rows = 28 + 20 * notes.len();
    let scale = 0.46 * (size - text_rows.min(size / 2)) as f64 / extent;
    let centre_y = 28.0 + (size - text_rows.min(size / 2)) as f64 / 2.0;
    let mut canvas = Canvas {
        w: size * panels.len(),
        h: size,
        rgb: vec![255; 3 * size * size * panels.len()],
    };
    for (k, panel) in panels.iter().enumerate() {
        let ox = (k * size) as f64 + size as f64 / 2.0;
        let to_px = |p: &[f32; 3]| {
            let (u, v) = project(p);
            (ox + u * scale, centre_y - v * scale)
        };
        let longest = panel.layers.iter().map(|l| l.points.len()).max().unwrap_or(0);
        for i in 0..longest {
            // Which layer goes last alternates, so where points coincide each shows in turn.
            let order: Vec<&Layer> = if i % 2 == 0 {
                panel.layers.iter().collect()
            } else {
                panel.layers.iter().rev().collect()
            };
            for l in order {
                // Each layer spread evenly over the turns, so a small one is not drawn first.
                let n = l.points.len();
                if n > 0 && (i * n) / longest != ((i + 1) * n) / longest {
                    let (x, y) = to_px(&l.points[i * n / longest]);
                    canvas.dot(x, y, l.radius, l.colour);
                }
            }
        }
        for (p, colour) in &panel.marks {
            let (x, y) = to_px(p);
            canvas.dot(x, y, 2, [0, 0, 0]);
            canvas.dot(x, y, 1, *colour);
        }
        canvas.text(k * size + 10, 8, &panel.title, 2, TEXT_RGB);
        if k > 0 {
            for y in 0..size - 20 * notes.len() - 4 {
                canvas.dot((k * size) as f64, y as f64, 0, [160, 160, 160]);
            }
        }
    }
    for (i, (line, colour)) in notes.iter().enumerate() {
        canvas.text(10, size - 20 * (notes.len() - i) + 2, line, 2, *colour);
    }
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, canvas.w as u32, canvas.h as u32);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header().map_err(|e| e.to_string())?;
    writer.write_image_data(&canvas.rgb).map_err(|e| e.to_string())?;
    writer.finish().map_err(|e| e.to_string())?;
    Ok(out)
}

/// One registration side by side: left the clouds as given, right the source moved onto the
/// target, with `marks` (superpoints in the target frame and their weights) coloured by
/// weight relative to the strongest one; under them the legend and the result's figures
/// (`figures`), in red when `alarm` (a result likely wrong).
pub fn pair_picture(
    src: &[[f32; 3]],
    aligned: &[[f32; 3]],
    tgt: &[[f32; 3]],
    marks: &[([f32; 3], f32)],
    figures: &str,
    alarm: bool,
) -> Result<Vec<u8>, String> {
    let strongest = marks.iter().map(|m| m.1).fold(f32::MIN_POSITIVE, f32::max) as f64;
    let panels = [
        Panel {
            layers: vec![Layer::new(tgt, TARGET_RGB), Layer::new(src, SOURCE_RGB)],
            marks: Vec::new(),
            title: "as given".into(),
        },
        Panel {
            layers: vec![Layer::new(tgt, TARGET_RGB), Layer::new(aligned, SOURCE_RGB)],
            marks: marks
                .iter()
                .map(|(p, w)| (*p, weight_colour(*w as f64 / strongest)))
                .collect(),
            title: if alarm {
                "registered: LIKELY WRONG".into()
            } else {
                "registered".into()
            },
        },
    ];
    let notes: Notes = vec![
        (
            "blue: source  yellow: target  squares: kept matches, purple weak to yellow strong".into(),
            TEXT_RGB,
        ),
        (figures.to_string(), if alarm { ALARM_RGB } else { TEXT_RGB }),
    ];
    render_png(&panels, tgt, 640, &notes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode(png: Vec<u8>) -> (u32, u32, Vec<u8>) {
        let mut d = png::Decoder::new(std::io::Cursor::new(png)).read_info().unwrap();
        let mut buf = vec![0; d.output_buffer_size().unwrap()];
        let info = d.next_frame(&mut buf).unwrap();
        (info.width, info.height, buf)
    }

    #[test]
    fn colours_and_a_picture_with_text_where_neither_cloud_hides_the_other() {
        assert_eq!(weight_colour(0.0), [68, 1, 84]);
        assert_eq!(weight_colour(1.0), [253, 231, 37]);
        // The source lies exactly on the target: drawn in turn, both colours show.
        let grid: Vec<[f32; 3]> = (0..400).map(|i| [(i % 20) as f32, (i / 20) as f32, 0.0]).collect();
        let (w, h, rgb) = decode(pair_picture(&grid, &grid, &grid, &[], "confidence 0.90", false).unwrap());
        assert_eq!((w, h), (1280, 640));
        let count = |c: [u8; 3]| rgb.chunks(3).filter(|p| *p == c).count();
        let right_half = |c: [u8; 3]| {
            rgb.chunks(3)
                .enumerate()
                .filter(|(i, p)| i % 1280 >= 640 && *p == c)
                .count()
        };
        assert!(
            right_half(SOURCE_RGB) > 50 && right_half(TARGET_RGB) > 50,
            "both clouds show"
        );
        assert!(count(TEXT_RGB) > 500, "titles, legend and figures are written");
        let (_, _, warned) = decode(pair_picture(&grid, &grid, &grid, &[], "confidence 0.10", true).unwrap());
        assert!(warned.chunks(3).filter(|p| *p == ALARM_RGB).count() > 100);
    }
}
