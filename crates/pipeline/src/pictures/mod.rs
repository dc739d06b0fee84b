//! Pictures that need no 3D viewer: SVG charts of an evaluation ([`charts`]), a PNG rendering of
//! one registration ([`raster`]), and both clouds coloured in one file for 3D viewers.

pub mod charts;
pub mod raster;

pub use charts::{bin_counts, recall_overlap_svg, weight_histogram_svg};
pub use raster::{SOURCE_RGB, TARGET_RGB, pair_picture, weight_colour};

use superreg_geometry::PointCloud;

/// Both clouds in one cloud, each in its colour (source blue, target yellow), for
/// `io::write_cloud`.
pub fn colored_pair(clouds: &[(&[[f32; 3]], [u8; 3])]) -> PointCloud {
    let mut out = PointCloud::default();
    let mut colors = Vec::new();
    for (pts, c) in clouds {
        out.points.extend_from_slice(pts);
        colors.extend(std::iter::repeat_n(*c, pts.len()));
    }
    out.colors = Some(colors);
    out
}
