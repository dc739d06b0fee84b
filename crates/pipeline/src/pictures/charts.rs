//! SVG charts of an evaluation: the histogram of correspondence weights (the paper's Fig. 3)
//! and registration recall against overlap. Axes end at round numbers with round ticks, the
//! weight axis spans the weights there are (they are often all below 0.1), and a bin with no
//! pairs is drawn as empty, not as a recall of 0.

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

/// The round number at or above `v` an axis ends at (1, 2, 2.5 or 5 times a power of ten) and
/// the step of its five ticks.
pub fn nice_axis(v: f64) -> (f64, f64) {
    if !(v.is_finite() && v > 0.0) {
        return (1.0, 0.2);
    }
    let p = 10f64.powf(v.log10().floor());
    let m = [1.0, 2.0, 2.5, 5.0, 10.0]
        .into_iter()
        .find(|m| m * p >= v * (1.0 - 1e-9))
        .unwrap_or(10.0);
    (m * p, m * p / 5.0)
}

/// A tick label with as many decimals as the step needs.
fn tick(v: f64, step: f64) -> String {
    let decimals = (-step.log10().floor()).max(0.0) as usize
        + usize::from((step / 10f64.powf(step.log10().floor()) - 2.5).abs() < 1e-9);
    format!("{v:.decimals$}")
}

/// One stacked series of a bar chart: a name, a colour, a value a bin (`None`: nothing there).
pub struct Series<'a> {
    pub name: &'a str,
    pub colour: &'a str,
    pub values: Vec<Option<f64>>,
}

/// A bar chart over `[0, x_top]` of stacked series up to `y_top` (`None`: the rounded
/// largest stack), with `counts` written over the bins when given.
fn bar_chart(
    title: &str,
    (x_label, x_top): (&str, f64),
    (y_label, y_top): (&str, Option<f64>),
    series: &[Series<'_>],
    counts: Option<&[usize]>,
) -> String {
    let (w, h, left, right, top, bottom) = (720.0, 420.0, 70.0, 20.0, 40.0, 60.0);
    let bins = series.first().map_or(0, |s| s.values.len());
    let stack = |k: usize| series.iter().filter_map(|s| s.values[k]).sum::<f64>();
    let (y_top, y_step) = match y_top {
        Some(t) => (t, t / 5.0),
        None => nice_axis((0..bins).map(stack).fold(0.0, f64::max)),
    };
    let (_, x_step) = nice_axis(x_top);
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
        let x = left + k as f64 * bw;
        let mut y = top + ph;
        for s in series {
            let Some(v) = s.values[k] else { continue };
            let bh = v / y_top * ph;
            y -= bh;
            svg += &format!(
                "<rect x=\"{:.2}\" y=\"{y:.2}\" width=\"{:.2}\" height=\"{bh:.2}\" fill=\"{}\"><title>{}: {}</title></rect>\n",
                x + 0.5,
                (bw - 1.0).max(0.5),
                s.colour,
                esc(s.name),
                v
            );
        }
        if let Some(c) = counts {
            let label = if c[k] == 0 {
                "none".to_string()
            } else {
                c[k].to_string()
            };
            svg += &format!(
                "<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"middle\" font-size=\"10\" fill=\"#555\">{label}</text>\n",
                x + bw / 2.0,
                y - 4.0
            );
        }
    }
    svg += &axes([h, left, top, pw, ph], (x_label, x_step), (y_label, y_step));
    svg += &legend(series, left + pw - 150.0, top);
    svg + "</svg>\n"
}

/// A chart's axes, ticks, grid lines and labels around the plot area at (`left`, `top`) of
/// `pw` by `ph` in a picture `h` high, five ticks an axis.
fn axes([h, left, top, pw, ph]: [f64; 5], (x_label, x_step): (&str, f64), (y_label, y_step): (&str, f64)) -> String {
    let mut svg = String::new();
    svg += &format!(
        "<line x1=\"{left}\" y1=\"{0}\" x2=\"{1}\" y2=\"{0}\" stroke=\"black\"/>\n<line x1=\"{left}\" y1=\"{top}\" x2=\"{left}\" y2=\"{0}\" stroke=\"black\"/>\n",
        top + ph,
        left + pw
    );
    for t in 0..=5 {
        let f = t as f64 / 5.0;
        let (x, y) = (left + f * pw, top + ph - f * ph);
        svg += &format!(
            "<text x=\"{x:.1}\" y=\"{:.1}\" text-anchor=\"middle\">{}</text>\n<text x=\"{:.1}\" y=\"{:.1}\" text-anchor=\"end\">{}</text>\n\
             <line x1=\"{left}\" y1=\"{y:.1}\" x2=\"{:.1}\" y2=\"{y:.1}\" stroke=\"#ddd\"/>\n",
            top + ph + 16.0,
            tick(t as f64 * x_step, x_step),
            left - 6.0,
            y + 4.0,
            tick(t as f64 * y_step, y_step),
            left + pw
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
    svg
}

/// The series' colour keys, one a line from (`x`, `top`).
fn legend(series: &[Series<'_>], x: f64, top: f64) -> String {
    let mut svg = String::new();
    for (i, s) in series.iter().enumerate() {
        let y = top + 8.0 + 18.0 * i as f64;
        svg += &format!(
            "<rect x=\"{:.1}\" y=\"{y:.1}\" width=\"12\" height=\"12\" fill=\"{}\"/><text x=\"{:.1}\" y=\"{:.1}\">{}</text>\n",
            x,
            s.colour,
            x + 18.0,
            y + 11.0,
            esc(s.name)
        );
    }
    svg
}

/// The histogram of correspondence weights, inliers (within the radius under the ground
/// truth) stacked under outliers, over `[0, the rounded largest weight]`.
pub fn weight_histogram_svg(title: &str, weights: &[(f32, bool)], bins: usize) -> String {
    let largest = weights.iter().map(|w| w.0 as f64).fold(0.0, f64::max).min(1.0);
    let (top, _) = nice_axis(largest);
    let count = |inl: bool| {
        bin_counts(
            weights.iter().filter(|w| w.1 == inl).map(|w| w.0 as f64),
            0.0,
            top,
            bins,
        )
        .into_iter()
        .map(|c| Some(c as f64))
        .collect::<Vec<_>>()
    };
    bar_chart(
        title,
        ("correspondence weight C(x_i, y_i)", top),
        ("correspondences", None),
        &[
            Series {
                name: "inliers",
                colour: "#2a9d4a",
                values: count(true),
            },
            Series {
                name: "outliers",
                colour: "#d1495b",
                values: count(false),
            },
        ],
        None,
    )
}

/// Registration recall in bins of overlap ratio, from 0 to 1, each bar with its pair count;
/// a bin with no pairs is left empty.
pub fn recall_overlap_svg(title: &str, pairs: &[(f64, bool)], bins: usize) -> String {
    let all = bin_counts(pairs.iter().map(|p| p.0), 0.0, 1.0, bins);
    let ok = bin_counts(pairs.iter().filter(|p| p.1).map(|p| p.0), 0.0, 1.0, bins);
    let recall: Vec<Option<f64>> = all
        .iter()
        .zip(&ok)
        .map(|(&a, &s)| (a > 0).then(|| s as f64 / a as f64))
        .collect();
    bar_chart(
        title,
        ("overlap ratio", 1.0),
        ("registration recall", Some(1.0)),
        &[Series {
            name: "recall",
            colour: "#3a6ea5",
            values: recall,
        }],
        Some(&all),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn axes_end_at_round_numbers_and_empty_bins_stay_empty() {
        assert_eq!(nice_axis(0.92), (1.0, 0.2));
        assert_eq!(nice_axis(0.083), (0.1, 0.02));
        assert_eq!(nice_axis(37.0), (50.0, 10.0));
        assert_eq!(nice_axis(180.0), (200.0, 40.0));
        assert_eq!(nice_axis(0.0), (1.0, 0.2));
        assert_eq!(tick(0.04, 0.02), "0.04");
        assert_eq!(tick(40.0, 10.0), "40");
        assert_eq!(tick(1.5, 0.5), "1.5");
        assert_eq!(
            bin_counts([0.0, 0.05, 0.5, 1.0, 2.0, f64::NAN].into_iter(), 0.0, 1.0, 10),
            vec![2, 0, 0, 0, 0, 1, 0, 0, 0, 2]
        );
        let svg = weight_histogram_svg("3DMatch <test>", &[(0.01, true), (0.07, false)], 20);
        assert!(svg.starts_with("<svg") && svg.contains("3DMatch &lt;test&gt;") && svg.trim_end().ends_with("</svg>"));
        assert_eq!(svg.matches("<title>inliers: 1</title>").count(), 1);
        assert!(svg.contains(">0.10</text>"), "the weight axis ends at 0.1: {svg}");
        // Two pairs at overlap 0.35, one registered; nothing elsewhere.
        let svg = recall_overlap_svg("r", &[(0.35, true), (0.36, false)], 10);
        assert_eq!(svg.matches("<title>recall:").count(), 1, "one bar, the others empty");
        assert!(svg.contains("<title>recall: 0.5</title>"));
        assert_eq!(svg.matches(">none</text>").count(), 9);
        assert!(
            svg.contains(">1.0</text>") && svg.contains(">0.2</text>"),
            "recall axis 0 to 1 by 0.2"
        );
    }
}
