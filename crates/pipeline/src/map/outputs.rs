//! What `map` leaves in its output folder, each file written atomically: `poses.json` (every
//! scan's pose and every edge's fate), `trajectory.log` (the 3DMatch / Open3D format, each
//! block `i i i+1` and the scan-to-map matrix), the merged cloud `map.ply` (voxel-downsampled,
//! per-scan colours on request), a top view `map.png` and the edge table `edges.csv`. A
//! folder that falls apart gets the cloud, the log and the view of each further group as
//! `map-group-K.ply` and so on, group 0 holding the first scan.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use superreg_geometry::PointCloud;
use superreg_geometry::io::atomic::write_atomic;
use superreg_geometry::io::write_cloud;
use superreg_geometry::neighbors::median_spacing;
use superreg_geometry::transform::Rigid;
use superreg_geometry::voxel::voxel_subsample_cloud;

use super::{EdgeStatus, MapResult};
use crate::pictures::raster::{Layer, Notes, Panel, render_png};

/// Distinct colours for the scans of a map, in turn.
pub const PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// How the merged cloud is written.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutputOptions {
    /// The merged cloud's voxel size (input units); `None`: the first scan's median spacing.
    pub voxel: Option<f64>,
    /// Colour each scan's points by [`PALETTE`] (else the scans' own colours, where all have them).
    pub colors: bool,
}

fn suffix(group: usize) -> String {
    if group == 0 {
        String::new()
    } else {
        format!("-group-{group}")
    }
}

/// The trajectory of one group: the scans' index in the folder, their pose.
pub fn trajectory_log(map: &MapResult, group: usize) -> String {
    let mut out = String::new();
    for (i, s) in map.scans.iter().enumerate().filter(|(_, s)| s.group == group) {
        out.push_str(&format!("{i} {i} {}\n", i + 1));
        for row in &s.pose {
            out.push_str(&format!(
                "{:.10e} {:.10e} {:.10e} {:.10e}\n",
                row[0], row[1], row[2], row[3]
            ));
        }
    }
    out
}

/// One line an edge: the scans by name, its fate and figures.
pub fn edges_csv(map: &MapResult) -> String {
    let mut out =
        String::from("from,to,source,target,odometry,status,confidence,line,residual_deg,residual_translation,error\n");
    let num = |v: Option<f64>| v.map_or(String::new(), |v| format!("{v:.6}"));
    for e in &map.edges {
        let status = serde_json::to_value(e.status).expect("a unit enum");
        out.push_str(&format!(
            "{},{},{},{},{},{},{},{},{},{},{},\"{}\"\n",
            e.from,
            e.to,
            map.scans[e.from].file,
            map.scans[e.to].file,
            e.odometry,
            status.as_str().unwrap_or(""),
            num(e.confidence),
            e.likely_wrong.map_or(String::new(), |w| w.to_string()),
            num(e.line),
            num(e.residual_deg),
            num(e.residual_translation),
            e.error.as_deref().unwrap_or("").replace('"', "'")
        ));
    }
    out
}

/// The merged cloud of one group, in its map frame, voxel-downsampled.
pub fn merged(map: &MapResult, clouds: &[&PointCloud], group: usize, opts: &OutputOptions) -> PointCloud {
    let all_coloured = clouds.iter().all(|c| c.colors.is_some());
    let mut out = PointCloud::default();
    let mut colors = Vec::new();
    for (k, (scan, cloud)) in map.scans.iter().zip(clouds).enumerate() {
        if scan.group != group {
            continue;
        }
        let pose = Rigid::from_rows4(&scan.pose);
        out.points.extend(cloud.points.iter().map(|p| pose.apply_f32(p)));
        if opts.colors {
            colors.extend(std::iter::repeat_n(PALETTE[k % PALETTE.len()], cloud.len()));
        } else if all_coloured {
            colors.extend_from_slice(cloud.colors.as_deref().unwrap_or_default());
        }
    }
    if opts.colors || all_coloured {
        out.colors = Some(colors);
    }
    let first = map.scans.iter().position(|s| s.group == group).unwrap_or(0);
    let voxel = opts
        .voxel
        .or_else(|| median_spacing(&clouds[first].points, 20_000))
        .unwrap_or(map.radius / 200.0);
    voxel_subsample_cloud(&out, voxel as f32)
}

/// A top view of one group (the map's two broadest axes), each scan in its palette colour.
pub fn top_view(map: &MapResult, clouds: &[&PointCloud], group: usize) -> Result<Vec<u8>, String> {
    let moved: Vec<(usize, Vec<[f32; 3]>)> = map
        .scans
        .iter()
        .zip(clouds)
        .enumerate()
        .filter(|(_, (s, _))| s.group == group)
        .map(|(k, (s, c))| {
            let pose = Rigid::from_rows4(&s.pose);
            let step = (c.len() / 20_000).max(1);
            (k, c.points.iter().step_by(step).map(|p| pose.apply_f32(p)).collect())
        })
        .collect();
    let reference: Vec<[f32; 3]> = moved.iter().flat_map(|(_, p)| p.iter().copied()).collect();
    let count = |s: EdgeStatus| map.edges.iter().filter(|e| e.status == s).count();
    let panel = Panel {
        layers: moved
            .iter()
            .map(|(k, p)| Layer::new(p, PALETTE[k % PALETTE.len()]))
            .collect(),
        marks: Vec::new(),
        title: format!(
            "map of {} scans{}",
            moved.len(),
            if group > 0 {
                format!(", group {group}")
            } else {
                String::new()
            }
        ),
    };
    let notes: Notes = vec![(
        format!(
            "{} of {} pairs kept, {} pruned, {} failed",
            count(EdgeStatus::Kept),
            map.edges.len(),
            count(EdgeStatus::Pruned),
            count(EdgeStatus::Failed)
        ),
        [40, 40, 40],
    )];
    render_png(&[panel], &reference, 1000, &notes)
}

/// `p` made absolute through its nearest existing ancestor (which is canonicalized).
fn absolute(p: &Path) -> Result<PathBuf> {
    let mut existing = p.to_path_buf();
    let mut rest = Vec::new();
    while !existing.as_os_str().is_empty() && !existing.exists() {
        let Some(name) = existing.file_name() else { break };
        rest.push(name.to_os_string());
        existing.pop();
    }
    let base = if existing.as_os_str().is_empty() {
        std::env::current_dir()?
    } else {
        std::fs::canonicalize(&existing)?
    };
    Ok(rest.iter().rev().fold(base, |acc, r| acc.join(r)))
}

/// Refuses an output folder that is a file, or lies inside the scans' folder (where its
/// `map.ply` would be read as a scan by the next map or training of that folder).
pub fn check_output_folder(scans: &Path, out: &Path) -> Result<()> {
    if out.is_file() {
        anyhow::bail!("{}: a file, not a folder", out.display());
    }
    let inside = std::fs::canonicalize(scans).is_ok_and(|dir| absolute(out).is_ok_and(|o| o.starts_with(&dir)));
    if inside {
        anyhow::bail!(
            "{}: inside the scans' folder, where its map.ply would be read as a scan next time; choose a folder outside {}",
            out.display(),
            scans.display()
        );
    }
    Ok(())
}

/// Writes every output into `out` (created if missing); returns the files written.
pub fn write_outputs(
    out: &Path,
    map: &MapResult,
    clouds: &[&PointCloud],
    opts: &OutputOptions,
) -> Result<Vec<PathBuf>> {
    std::fs::create_dir_all(out).with_context(|| format!("{}: cannot create the output folder", out.display()))?;
    let written = std::cell::RefCell::new(Vec::new());
    let put_written = |path: PathBuf| written.borrow_mut().push(path);
    let put = |name: String, bytes: &[u8]| -> Result<()> {
        let path = out.join(name);
        write_atomic(&path, bytes)?;
        put_written(path);
        Ok(())
    };
    put("poses.json".into(), serde_json::to_string_pretty(map)?.as_bytes())?;
    put("edges.csv".into(), edges_csv(map).as_bytes())?;
    for group in 0..map.groups {
        put(
            format!("trajectory{}.log", suffix(group)),
            trajectory_log(map, group).as_bytes(),
        )?;
        let png = top_view(map, clouds, group).map_err(|e| anyhow::anyhow!("map{}.png: {e}", suffix(group)))?;
        put(format!("map{}.png", suffix(group)), &png)?;
        let path = out.join(format!("map{}.ply", suffix(group)));
        write_cloud(&path, &merged(map, clouds, group, opts))?;
        put_written(path);
    }
    Ok(written.into_inner())
}
