//! Pictures that need no 3D viewer: SVG charts (the histogram of correspondence weights of the
//! paper's Fig. 3, registration recall against overlap) and a PNG rendering of one
//! registration, plus a coloured PLY of the aligned pair for 3D viewers.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// Source blue and target yellow, as in the paper's figures.
pub const SOURCE_RGB: [u8; 3] = [40, 100, 220];
pub const TARGET_RGB: [u8; 3] = [235, 185, 20];

fn esc(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

/// Counts of `values` (clamped into `[lo, hi]`) in `bins` equal bins.
pub fn bin_counts(values: impl Iterator<Item = f64>, lo: f64, hi: f64, bins: usize) -> Vec<usize> {
    let mut c = vec![0; bins];
    for v in values.filter(|v| v.is_finite()) {
        let k = ((v - lo) / (hi - lo) * bins as f64)
            .floor()
            .clamp(0.0, (bins - 1) as f64);
        c[k as usize] += 1;
    }
    c
}

/// A bar chart over `[lo, hi]` with one or more stacked series `(name, colour, counts)`.
fn bar_chart(title: &str, x_label: &str, y_label: &str, lo: f64, hi: f64, series: &[(&str, &str, Vec<f64>)]) -> String {
    let (w, h, left, right, top, bottom) = (720.0, 420.0, 70.0, 20.0, 40.0, 60.0);
    let bins = series.first().map_or(0, |s| s.2.len());
    let totals: Vec<f64> = (0..bins).map(|k| series.iter().map(|s| s.2[k]).sum()).collect();
    let ymax = totals.iter().cloned().fold(0.0, f64::max).max(1e-12);
    let (pw, ph) = (w - left - right, h - top - bottom);
    let mut svg = format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{w}\" height=\"{h}\" font-family=\"sans-serif\" font-size=\"12\">\n\
         <rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n\
         <text x=\"{}\" y=\"24\" text-anchor=\"middle\" font-size=\"15\">{}</text>\n",
        w / 2.0,
        esc(title)
    );
    let bw = pw / bins.max(1) as f64;
    for k in 0..bins {
        let mut y = top + ph;
        for (name, colour, counts) in series {
            let bh = counts[k] / ymax * ph;
            y -= bh;
            svg += &format!(
                "<rect x=\"{:.2}\" y=\"{y:.2}\" width=\"{:.2}\" height=\"{bh:.2}\" fill=\"{colour}\"><title>{}: {}</title></rect>\n",
                left + k as f64 * bw + 0.5,
                (bw - 1.0).max(0.5),
                esc(name),
                counts[k]
            );
        }
    }
    svg += &format!(
        "<line x1=\"{left}\" y1=\"{0}\" x2=\"{1}\" y2=\"{0}\" stroke=\"black\"/>\n<line x1=\"{left}\" y1=\"{top}\" x2=\"{left}\" y2=\"{0}\" stroke=\"black\"/>\n",
        top + ph,
        left + pw
    );
    for t in 0..=5 {
        let f = t as f64 / 5.0;
        let (x, y) = (left + f * pw, top + ph - f * ph);
        svg += &format!(
            "<text x=\"{x:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{:.2}</text>\n<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>\n",
            top + ph + 16.0,
            lo + f * (hi - lo),
            left - 6.0,
            y + 4.0,
            trim(f * ymax)
        );
    }
    svg += &format!(
        "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>\n<text x=\"16\" y=\"{:.1}\" text-anchor=\"middle\" transform=\"rotate(-90 16 {:.1})\">{}</text>\n",
        left + pw / 2.0,
        h - 18.0,
        esc(x_label),
        top + ph / 2.0,
        top + ph / 2.0,
        esc(y_label)
    );
    for (i, (name, colour, _)) in series.iter().enumerate() {
        let y = top + 8.0 + 18.0 * i as f64;
        svg += &format!(
            "<rect x=\"{:.1}\" y=\"{y:.1}\" width=\"12\" height=\"12\" fill=\"{colour}\"/><text x=\"{:.1}\" y=\"{:.1}\">{}</text>\n",
            left + pw - 150.0,
            left + pw - 132.0,
            y + 11.0,
            esc(name)
        );
    }
    svg + "</svg>\n"
}

fn trim(v: f64) -> String {
    if v >= 10.0 || v == 0.0 {
        format!("{v:.0}")
    } else {
        format!("{v:.2}")
    }
}

/// The histogram of correspondence weights, inliers (within the radius under the ground
/// truth) stacked under outliers.
pub fn weight_histogram_svg(title: &str, weights: &[(f32, bool)], bins: usize) -> String {
    let count = |inl: bool| {
        bin_counts(
            weights.iter().filter(|w| w.1 == inl).map(|w| w.0 as f64),
            0.0,
            1.0,
            bins,
        )
        .into_iter()
        .map(|c| c as f64)
        .collect::<Vec<_>>()
    };
    bar_chart(
        title,
        "correspondence weight C(x_i, y_i)",
        "correspondences",
        0.0,
        1.0,
        &[
            ("inliers", "#2a9d4a", count(true)),
            ("outliers", "#d1495b", count(false)),
        ],
    )
}

/// Registration recall in bins of overlap ratio (empty bins at zero).
pub fn recall_overlap_svg(title: &str, pairs: &[(f64, bool)], bins: usize) -> String {
    let all = bin_counts(pairs.iter().map(|p| p.0), 0.0, 1.0, bins);
    let ok = bin_counts(pairs.iter().filter(|p| p.1).map(|p| p.0), 0.0, 1.0, bins);
    let recall: Vec<f64> = all
        .iter()
        .zip(&ok)
        .map(|(&a, &s)| if a > 0 { s as f64 / a as f64 } else { 0.0 })
        .collect();
    bar_chart(
        title,
        "overlap ratio",
        "registration recall",
        0.0,
        1.0,
        &[("recall", "#3a6ea5", recall)],
    )
}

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
    pub layers: Vec<Layer<'a>>,
    /// Points drawn on top, each with its own colour.
    pub marks: Vec<([f32; 3], [u8; 3])>,
}

/// Panels side by side (each `size` pixels square, same projection and scale: the target's
/// broadest view) as PNG bytes.
pub fn render_png(panels: &[Panel<'_>], reference: &[[f32; 3]], size: usize) -> Result<Vec<u8>, String> {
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
    let scale = 0.46 * size as f64 / extent;
    let mut canvas = Canvas {
        w: size * panels.len(),
        h: size,
        rgb: vec![255; 3 * size * size * panels.len()],
    };
    for (k, panel) in panels.iter().enumerate() {
        let ox = (k * size) as f64 + size as f64 / 2.0;
        let to_px = |p: &[f32; 3]| {
            let (u, v) = project(p);
            (ox + u * scale, size as f64 / 2.0 - v * scale)
        };
        for l in &panel.layers {
            for p in l.points {
                let (x, y) = to_px(p);
                canvas.dot(x, y, l.radius, l.colour);
            }
        }
        for (p, colour) in &panel.marks {
            let (x, y) = to_px(p);
            canvas.dot(x, y, 3, [0, 0, 0]);
            canvas.dot(x, y, 2, *colour);
        }
        if k > 0 {
            for y in 0..size {
                canvas.dot((k * size) as f64, y as f64, 0, [160, 160, 160]);
            }
        }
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
/// weight relative to the strongest one.
pub fn pair_picture(
    src: &[[f32; 3]],
    aligned: &[[f32; 3]],
    tgt: &[[f32; 3]],
    marks: &[([f32; 3], f32)],
) -> Result<Vec<u8>, String> {
    let strongest = marks.iter().map(|m| m.1).fold(f32::MIN_POSITIVE, f32::max) as f64;
    let panels = [
        Panel {
            layers: vec![Layer::new(tgt, TARGET_RGB), Layer::new(src, SOURCE_RGB)],
            marks: Vec::new(),
        },
        Panel {
            layers: vec![Layer::new(tgt, TARGET_RGB), Layer::new(aligned, SOURCE_RGB)],
            marks: marks
                .iter()
                .map(|(p, w)| (*p, weight_colour(*w as f64 / strongest)))
                .collect(),
        },
    ];
    render_png(&panels, tgt, 640)
}

/// A binary little-endian PLY of coloured clouds (`x y z` float, `red green blue` uchar).
pub fn colored_ply(clouds: &[(&[[f32; 3]], [u8; 3])]) -> Vec<u8> {
    let n: usize = clouds.iter().map(|c| c.0.len()).sum();
    let mut out = format!(
        "ply\nformat binary_little_endian 1.0\ncomment superreg: source blue, target yellow\nelement vertex {n}\n\
         property float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    )
    .into_bytes();
    for (pts, c) in clouds {
        for p in pts.iter() {
            for v in p {
                out.extend_from_slice(&v.to_le_bytes());
            }
            out.extend_from_slice(c);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bins_colours_and_files() {
        assert_eq!(
            bin_counts([0.0, 0.05, 0.5, 1.0, 2.0, f64::NAN].into_iter(), 0.0, 1.0, 10),
            vec![2, 0, 0, 0, 0, 1, 0, 0, 0, 2]
        );
        assert_eq!(weight_colour(0.0), [68, 1, 84]);
        assert_eq!(weight_colour(1.0), [253, 231, 37]);
        let svg = weight_histogram_svg("3DMatch <test>", &[(0.1, true), (0.9, false)], 20);
        assert!(svg.starts_with("<svg") && svg.contains("3DMatch &lt;test&gt;") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<title>inliers: 1</title>").count(), 1);
        let pts = [[0.0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 2.0, 0.0]];
        let png = render_png(
            &[Panel {
                layers: vec![Layer {
                    points: &pts,
                    colour: SOURCE_RGB,
                    radius: 1,
                }],
                marks: vec![(pts[1], weight_colour(0.5))],
            }],
            &pts,
            64,
        )
        .unwrap();
        let info = png::Decoder::new(std::io::Cursor::new(png)).read_info().unwrap();
        assert_eq!((info.info().width, info.info().height), (64, 64));
        let ply = colored_ply(&[(&pts, SOURCE_RGB), (&pts[..1], TARGET_RGB)]);
        let cloud = superreg_geometry::io::ply::parse(&ply).unwrap();
        assert_eq!(cloud.len(), 4);
    }
}
