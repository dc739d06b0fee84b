//! `eval CONFIG --checkpoint CKPT`: a checkpoint on a config's benchmark split with that
//! benchmark's protocol (method-notes §4). Per pair: the estimate, errors, inlier ratio of the
//! kept correspondences and stage times; per benchmark: ModelNet's RRE / RTE / Chamfer
//! distance over all pairs, KITTI's recall (RRE < 5 deg, RTE < 2 m) with errors over the
//! successes, and 3DMatch's per-scene RR / RRE / RTE from the written `est.log` files (the same
//! code as the model-free `eval --protocol 3dmatch`) plus IR and FMR.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use burn::tensor::Device;
use serde::Serialize;
use serde_json::{Value, json};
use superreg_data::PairDataset;
use superreg_data::threedmatch::{Fragments, benchmark_pairs};
use superreg_geometry::io::atomic::write_atomic;
use superreg_geometry::io::threedmatch::{LogEntry, format_log};
use superreg_geometry::metrics::correspondence::{
    FMR_THRESHOLD, INLIER_DISTANCE, inlier_ratio, mean_match_stats, scene_match_stats,
};
use superreg_geometry::metrics::kitti::{kitti_pair, kitti_summary};
use superreg_geometry::metrics::modelnet::{chamfer_distance, modelnet_pair, modelnet_summary};
use superreg_geometry::transform::Rigid;
use superreg_model::RegistrationModel;
use superreg_model::model::StageTimes;

use crate::config::{Config, DatasetSection, FragmentFormat};
use crate::evaluate::{PairResult, eval_seed, score, summarise};
use crate::loader::{Prepared, prefetch, prepare};
use crate::pictures;
use crate::pipeline::batch;

/// Seconds per pair in each stage (a batch's time split evenly over its pairs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct PairTimes {
    pub preprocess: f64,
    pub backbone: f64,
    pub transformer: f64,
    /// Correlation, correspondences and the outlier filter.
    pub matching: f64,
    /// The weighted Kabsch (or RANSAC) solve.
    pub solve: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairRecord {
    pub index: usize,
    pub est: [[f64; 4]; 4],
    pub gt: [[f64; 4]; 4],
    pub rre_deg: f64,
    pub rte: f64,
    pub success: bool,
    /// Correspondences used for the pose, their mean weight and their inlier ratio at
    /// [`INLIER_DISTANCE`] under the ground truth.
    pub kept: usize,
    pub mean_weight: f64,
    pub inlier_ratio: f64,
    /// Mean soft overlap label of the source superpoints (the overlap ratio of the pair).
    pub overlap: f64,
    pub times: PairTimes,
    /// Weight of every correspondence and whether it is an inlier (within the InfoNCE
    /// positive radius under the ground truth): the weight histogram's data.
    #[serde(skip)]
    pub weights: Vec<(f32, bool)>,
}

impl PairRecord {
    pub fn result(&self) -> PairResult {
        PairResult {
            index: self.index,
            rre_deg: self.rre_deg,
            rte: self.rte,
            success: self.success,
        }
    }
}

/// Registers every pair of `dataset` and records it (in index order).
pub fn run_pairs(
    cfg: &Config,
    model: &RegistrationModel,
    dataset: &dyn PairDataset,
    overlap_radius: f32,
    device: &Device,
    mut progress: impl FnMut(usize),
) -> Result<Vec<PairRecord>> {
    let bs = cfg.training.batch_size;
    let pcfg = cfg.pyramid();
    let make = |j: usize| -> Result<(Prepared, f64)> {
        let clock = Instant::now();
        let items: Vec<(usize, u64)> = (j * bs..((j + 1) * bs).min(dataset.len()))
            .map(|i| (i, eval_seed(cfg, i)))
            .collect();
        let p = prepare(dataset, &items, &pcfg, overlap_radius)?;
        Ok((p, clock.elapsed().as_secs_f64()))
    };
    let inlier_radius = cfg.loss_radii().0;
    let mut out = Vec::with_capacity(dataset.len());
    prefetch(
        dataset.len().div_ceil(bs),
        cfg.training.workers,
        cfg.training.queue,
        make,
        |_, (p, prep)| {
            let mut st = StageTimes::default();
            let o = model.forward_timed(&batch(&p.pyramids, device), Some(&mut st));
            let est = o.head.host_poses();
            let scored = score(cfg, &p.indices, &est, &p.poses);
            let n = p.indices.len() as f64;
            for (b, r) in scored.into_iter().enumerate() {
                let m = &o.head.pairs[b].kept;
                let (sp, tp) = (o.src.host_points(b), o.tgt.host_points(b));
                let (ms, mt) = m.host_indices();
                let s: Vec<[f32; 3]> = ms.iter().map(|&i| sp[i as usize]).collect();
                let t: Vec<[f32; 3]> = mt.iter().map(|&i| tp[i as usize]).collect();
                let w = host_weights(&m.weights);
                let all = &o.head.pairs[b].all;
                let (all_src, all_tgt) = all.host_indices();
                let weights = all_src
                    .iter()
                    .zip(&all_tgt)
                    .zip(host_weights(&all.weights))
                    .map(|((&i, &j), w)| {
                        let d = p.poses[b].apply_f32(&sp[i as usize]);
                        let t = tp[j as usize];
                        let d2: f64 = (0..3).map(|k| (d[k] as f64 - t[k] as f64).powi(2)).sum();
                        (w, d2.sqrt() < inlier_radius)
                    })
                    .collect();
                let labels = &p.src_labels[b];
                out.push(PairRecord {
                    index: r.index,
                    est: est[b].to_rows4(),
                    gt: p.poses[b].to_rows4(),
                    rre_deg: r.rre_deg,
                    rte: r.rte,
                    success: r.success,
                    kept: s.len(),
                    mean_weight: w.iter().map(|&v| v as f64).sum::<f64>() / w.len().max(1) as f64,
                    inlier_ratio: inlier_ratio(&s, &t, &p.poses[b], INLIER_DISTANCE),
                    overlap: labels.iter().map(|&v| v as f64).sum::<f64>() / labels.len().max(1) as f64,
                    weights,
                    times: PairTimes {
                        preprocess: prep / n,
                        backbone: st.backbone / n,
                        transformer: st.transformer / n,
                        matching: st.matching / n,
                        solve: st.solve / n,
                    },
                });
            }
            progress(p.indices.len());
            Ok(true)
        },
    )?;
    Ok(out)
}

/// Writes every pair of `dataset` exactly as `run_pairs` gives it to the model (the same
/// per-index seeds): `<index>_src.ply`, `<index>_tgt.ply` and `pairs.json`, a list of
/// `{index, src, tgt, gt}` with `gt` the 4x4 pose that maps the source into the target. Another
/// method (FPFH + RANSAC: `scripts/fpfh_ransac.py`) can then be scored on the same pairs.
pub fn export_pairs(cfg: &Config, dataset: &dyn PairDataset, dir: &Path) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).with_context(|| format!("{}: cannot create", dir.display()))?;
    let mut list = Vec::with_capacity(dataset.len());
    for i in 0..dataset.len() {
        let pair = dataset
            .get(i, eval_seed(cfg, i))
            .map_err(|e| anyhow::anyhow!("pair {i}: {e}"))?;
        let (src, tgt) = (format!("{i:04}_src.ply"), format!("{i:04}_tgt.ply"));
        for (name, points) in [(&src, pair.src), (&tgt, pair.tgt)] {
            let path = dir.join(name);
            superreg_geometry::io::ply::write(&path, &superreg_geometry::PointCloud::from_points(points))
                .with_context(|| format!("{}: cannot write", path.display()))?;
        }
        list.push(json!({"index": i, "src": src, "tgt": tgt, "gt": pair.pose.to_rows4()}));
    }
    let path = dir.join("pairs.json");
    write_atomic(&path, serde_json::to_string_pretty(&list)?.as_bytes())
        .with_context(|| format!("{}: cannot write", path.display()))?;
    Ok(path)
}

pub fn host_weights(t: &burn::tensor::Tensor<1>) -> Vec<f32> {
    superreg_model::host::floats(t.clone())
}

fn rigid(m: &[[f64; 4]; 4]) -> Rigid {
    Rigid::from_rows4(m)
}

fn mean_times(records: &[PairRecord]) -> PairTimes {
    let n = records.len().max(1) as f64;
    let sum = |f: fn(&PairTimes) -> f64| records.iter().map(|r| f(&r.times)).sum::<f64>() / n;
    PairTimes {
        preprocess: sum(|t| t.preprocess),
        backbone: sum(|t| t.backbone),
        transformer: sum(|t| t.transformer),
        matching: sum(|t| t.matching),
        solve: sum(|t| t.solve),
    }
}

/// The scene and fragment number of a fragment path (`.../<scene>/cloud_bin_<k>.<ext>`).
fn fragment_id(path: &str) -> Option<(String, usize)> {
    let p = Path::new(path);
    let scene = p.parent()?.file_name()?.to_string_lossy().into_owned();
    let k = p
        .file_stem()?
        .to_string_lossy()
        .strip_prefix("cloud_bin_")?
        .parse()
        .ok()?;
    Some((scene, k))
}

/// Writes `<out>/est/<scene>/est.log` (the benchmark's own format: fragment `j` into `i`) and
/// scores them with the benchmark protocol; adds per-scene IR and FMR.
fn threedmatch_report(cfg: &Config, records: &[PairRecord], out: &Path) -> Result<(Value, String)> {
    let Some(DatasetSection::ThreeDMatch {
        root,
        benchmark,
        fragments,
        ..
    }) = &cfg.dataset
    else {
        unreachable!("called for 3DMatch configs")
    };
    let bench = root.join("benchmarks").join(benchmark);
    let fmt = match fragments {
        FragmentFormat::Pth => Fragments::Pth,
        FragmentFormat::Ply => Fragments::Ply,
    };
    let pairs = benchmark_pairs(&bench, fmt)?;
    let mut scenes: Vec<(String, Vec<LogEntry>, Vec<f64>)> = Vec::new();
    for r in records {
        let p = &pairs[r.index];
        let (Some((scene, j)), Some((_, i))) = (fragment_id(&p.src), fragment_id(&p.tgt)) else {
            anyhow::bail!(
                "{}: pair {} has fragment paths without a scene and number",
                bench.display(),
                r.index
            );
        };
        if scenes.last().is_none_or(|s| s.0 != scene) {
            scenes.push((scene.clone(), Vec::new(), Vec::new()));
        }
        let s = scenes.last_mut().expect("pushed");
        s.1.push(LogEntry {
            i,
            j,
            n_frames: 0,
            pose: rigid(&r.est),
        });
        s.2.push(r.inlier_ratio);
    }
    let est_dir = out.join("est");
    for (scene, log, _) in &scenes {
        write_atomic(&est_dir.join(scene).join("est.log"), format_log(log).as_bytes())?;
    }
    let recall = crate::protocol_eval::evaluate_3dmatch(&bench, &est_dir)?;
    let report = crate::protocol_eval::Report::from(&recall);
    let stats: Vec<_> = scenes.iter().map(|s| scene_match_stats(&s.2, FMR_THRESHOLD)).collect();
    let mean = mean_match_stats(&stats);
    let per_scene: Vec<Value> = scenes
        .iter()
        .zip(&stats)
        .map(|(s, m)| json!({"scene": s.0, "ir": m.inlier_ratio, "fmr": m.feature_matching_recall}))
        .collect();
    let table = crate::protocol_eval::render(&report)
        + &format!(
            "IR {:.1} %  FMR {:.1} %\n",
            100.0 * mean.inlier_ratio,
            100.0 * mean.feature_matching_recall
        );
    let json = json!({
        "protocol": "3dmatch", "benchmark": benchmark, "recall": report,
        "ir": mean.inlier_ratio, "fmr": mean.feature_matching_recall, "match_scenes": per_scene,
        "est_dir": est_dir.display().to_string(),
    });
    Ok((json, table))
}

fn opt(v: Option<f64>) -> String {
    v.map_or("-".into(), |x| format!("{x:.4}"))
}

/// The protocol figures of `records` for the config's dataset, as JSON and as lines for the
/// screen; writes `est.log` files for 3DMatch under `out`.
pub fn protocol_report(
    cfg: &Config,
    dataset: &dyn PairDataset,
    records: &[PairRecord],
    out: &Path,
    benchmark: bool,
) -> Result<(Value, String)> {
    let kind = cfg.dataset.as_ref().map_or("none", DatasetSection::name);
    Ok(match kind {
        // The benchmark's est.log / gt.log protocol indexes the benchmark's own pairs: only
        // the test split is that list.
        "3dmatch" if benchmark => threedmatch_report(cfg, records, out)?,
        "3dmatch" => {
            let ratios: Vec<f64> = records.iter().map(|r| r.inlier_ratio).collect();
            let m = scene_match_stats(&ratios, FMR_THRESHOLD);
            let line = format!(
                "3DMatch split pairs: IR {:.1} %  FMR {:.1} % (registration recall is the benchmark's protocol: --split test)\n",
                100.0 * m.inlier_ratio,
                100.0 * m.feature_matching_recall
            );
            let j = json!({"protocol": "3dmatch-split", "pairs": records.len(), "ir": m.inlier_ratio, "fmr": m.feature_matching_recall});
            (j, line)
        }
        "kitti" => {
            let pairs: Vec<_> = records
                .iter()
                .map(|r| kitti_pair(&rigid(&r.est), &rigid(&r.gt)))
                .collect();
            let s = kitti_summary(&pairs);
            let line = format!(
                "KITTI: RR {:.1} %, RRE {} deg, RTE {} m (means over successful pairs)\n",
                100.0 * s.recall,
                opt(s.rre_deg),
                opt(s.rte_m)
            );
            let j =
                json!({"protocol": "kitti", "pairs": s.pairs, "rr": s.recall, "rre_deg": s.rre_deg, "rte_m": s.rte_m});
            (j, line)
        }
        _ => {
            // ModelNet and the demo: errors over all pairs, and the Chamfer distance against
            // the clean shape (the pair is rebuilt from its seed for the clouds).
            let mut pairs = Vec::with_capacity(records.len());
            for r in records {
                let (est, gt) = (rigid(&r.est), rigid(&r.gt));
                let mut m = modelnet_pair(&est, &gt);
                let s = dataset
                    .get(r.index, eval_seed(cfg, r.index))
                    .map_err(anyhow::Error::msg)?;
                m.chamfer = s
                    .raw
                    .as_ref()
                    .map(|raw| chamfer_distance(&s.src, &s.tgt, raw, &est, &gt));
                pairs.push(m);
            }
            let s = modelnet_summary(&pairs);
            let line = format!(
                "ModelNet protocol: RRE {:.3} deg, RTE {:.4}, CD {} (means over all pairs)\n",
                s.err_r_deg_mean,
                s.err_t_mean,
                opt(s.chamfer_dist)
            );
            let j = json!({
                "protocol": "modelnet", "pairs": s.pairs, "rre_deg_mean": s.err_r_deg_mean,
                "rre_deg_rmse": s.err_r_deg_rmse, "rte_mean": s.err_t_mean, "rte_rmse": s.err_t_rmse,
                "euler_r_rmse": s.r_rmse, "euler_r_mae": s.r_mae, "t_rmse": s.t_rmse, "t_mae": s.t_mae,
                "chamfer_distance": s.chamfer_dist,
            });
            (j, line)
        }
    })
}

/// What `eval` writes and prints.
pub struct EvalOutput {
    pub json: Value,
    pub csv: String,
    pub table: String,
}

/// Per-pair CSV rows.
pub fn pairs_csv(records: &[PairRecord]) -> String {
    let mut s = String::from(
        "index,rre_deg,rte,success,kept,mean_weight,inlier_ratio,overlap,t_preprocess,t_backbone,t_transformer,t_matching,t_solve\n",
    );
    for r in records {
        s += &format!(
            "{},{:.6},{:.6},{},{},{:.6},{:.6},{:.4},{:.6},{:.6},{:.6},{:.6},{:.6}\n",
            r.index,
            r.rre_deg,
            r.rte,
            r.success,
            r.kept,
            r.mean_weight,
            r.inlier_ratio,
            r.overlap,
            r.times.preprocess,
            r.times.backbone,
            r.times.transformer,
            r.times.matching,
            r.times.solve
        );
    }
    s
}

/// Puts the report together: the protocol figures, the config's success summary and the mean
/// stage times.
/// The report of `records` of `dataset`; `benchmark` when they are the config's test split
/// (the 3DMatch benchmark protocol runs on its own pair list only).
pub fn assemble(
    cfg: &Config,
    dataset: &dyn PairDataset,
    records: &[PairRecord],
    out: &Path,
    benchmark: bool,
) -> Result<EvalOutput> {
    let (protocol, lines) = protocol_report(cfg, dataset, records, out, benchmark)?;
    let results: Vec<PairResult> = records.iter().map(PairRecord::result).collect();
    let summary = summarise(&results);
    let times = mean_times(records);
    let mut table = format!(
        "{} pairs: success {:.1} % (RRE < {} deg, RTE < {}), mean RRE {:.3} deg, mean RTE {:.4}\n",
        summary.pairs,
        100.0 * summary.success_rate,
        cfg.evaluation.success_rre_deg,
        cfg.evaluation.success_rte,
        summary.rre_mean,
        summary.rte_mean
    );
    table += &lines;
    table += &format!(
        "time per pair (s): preprocessing {:.4}, backbone {:.4}, transformer {:.4}, matching {:.4}, solve {:.4}\n",
        times.preprocess, times.backbone, times.transformer, times.matching, times.solve
    );
    let json = json!({
        "dataset": cfg.dataset.as_ref().map(DatasetSection::name),
        "summary": summary,
        "protocol": protocol,
        "time_per_pair": times,
    });
    Ok(EvalOutput {
        json,
        csv: pairs_csv(records),
        table,
    })
}

/// Writes `report.json`, `pairs.csv`, `pairs.json`, and the pictures `weights.svg` (the
/// histogram of correspondence weights) and `recall_overlap.svg` under `out`.
pub fn write_outputs(out: &Path, o: &EvalOutput, records: &[PairRecord], title: &str) -> Result<Vec<PathBuf>> {
    let weights: Vec<(f32, bool)> = records.iter().flat_map(|r| r.weights.iter().copied()).collect();
    let overlaps: Vec<(f64, bool)> = records.iter().map(|r| (r.overlap, r.success)).collect();
    let files = [
        (out.join("report.json"), serde_json::to_string_pretty(&o.json)?),
        (out.join("pairs.csv"), o.csv.clone()),
        (out.join("pairs.json"), serde_json::to_string(records)?),
        (
            out.join("weights.svg"),
            pictures::weight_histogram_svg(
                &format!("{title}: correspondence weights ({} correspondences)", weights.len()),
                &weights,
                40,
            ),
        ),
        (
            out.join("recall_overlap.svg"),
            pictures::recall_overlap_svg(
                &format!("{title}: registration recall against overlap ({} pairs)", records.len()),
                &overlaps,
                10,
            ),
        ),
    ];
    for (path, text) in &files {
        write_atomic(path, text.as_bytes()).with_context(|| format!("{}: cannot write", path.display()))?;
    }
    Ok(files.into_iter().map(|f| f.0).collect())
}
