//! The pair loop, the middle layer of evaluation: registers a split's pairs with a model and
//! records each one (the estimate, errors, inlier ratio of the kept correspondences, stage
//! times: [`crate::score`]), then puts `eval`'s report together from the config's success
//! summary and the dataset's own protocol figures ([`crate::datasets::Benchmark::report`]:
//! ModelNet's errors and Chamfer distance, KITTI's recall, 3DMatch's `est.log` protocol).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use burn::tensor::Device;
use serde_json::{Value, json};
use superreg_data::PairDataset;
use superreg_geometry::io::atomic::write_atomic;
use superreg_geometry::metrics::correspondence::{INLIER_DISTANCE, inlier_ratio};
use superreg_geometry::transform::Rigid;
use superreg_model::RegistrationModel;
use superreg_model::model::StageTimes;
use superreg_pipeline::pictures;
use superreg_pipeline::prepare::batch;
use superreg_pipeline::refine::{Clouds, ICP_ITERATIONS, IcpPlan};

use crate::config::Config;
use crate::datasets::ReportInput;
use crate::loader::{Prepared, prefetch, prepare};
use crate::score::{PairRecord, PairTimes, Scores, eval_seed, score, summarise};

/// Registers every pair of `dataset` with `model` (an inference model on `device`), in batches
/// of the training batch size with the data prepared in the background, and scores it: what
/// validation and the `train` summary report.
pub fn evaluate(
    cfg: &Config,
    model: &RegistrationModel,
    dataset: &dyn PairDataset,
    overlap_radius: f32,
    device: &Device,
    progress: impl FnMut(usize),
) -> Result<Scores> {
    let records = run_pairs(cfg, model, dataset, overlap_radius, device, progress)?;
    Ok(Scores::of(&records, cfg.register.refine.refines()))
}

/// Pair `b`'s pose by the paper's inference from the network's correspondences: the top
/// `matcher.top_k_fraction` by weight (at least `min_keep`) into the weighted Kabsch (f64),
/// whatever filter the config infers with. A degenerate set gives the identity.
fn paper_pose(cfg: &Config, o: &superreg_model::output::ModelOutput, b: usize) -> Rigid {
    let all = &o.head.pairs[b].all;
    let (src, tgt) = all.host_indices();
    let weights = superreg_kernels::host::floats(all.weights.clone());
    let f = &cfg.head.filters;
    let count = superreg_model::filter::top_k_count(weights.len(), f.top_k_fraction, f.min_keep);
    let mut order: Vec<usize> = (0..weights.len()).collect();
    order.sort_by(|&a, &c| weights[c].total_cmp(&weights[a]));
    order.truncate(count);
    let (sp, tp) = (o.src.host_points(b), o.tgt.host_points(b));
    let point = |p: [f32; 3]| p.map(|v| v as f64);
    let a: Vec<[f64; 3]> = order.iter().map(|&k| point(sp[src[k] as usize])).collect();
    let c: Vec<[f64; 3]> = order.iter().map(|&k| point(tp[tgt[k] as usize])).collect();
    let w: Vec<f64> = order.iter().map(|&k| weights[k] as f64).collect();
    superreg_geometry::weighted_kabsch(&a, &c, &w).unwrap_or_else(|_| Rigid::identity())
}

/// The config's inference in words: the filter, then the refinement.
pub fn pipeline_name(cfg: &Config) -> String {
    let filter = match cfg.head.filters.filter {
        superreg_model::filter::Filter::TopK => "top-k weighted Kabsch",
        superreg_model::filter::Filter::None => "weighted Kabsch on every correspondence",
        superreg_model::filter::Filter::Ransac => "RANSAC on the correspondences",
    };
    match cfg.register.refine.describe() {
        Some(method) => format!("{filter}, then {method}"),
        None => filter.to_string(),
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
            .map(|i| (i, eval_seed(cfg.seed, i)))
            .collect();
        let p = prepare(dataset, &items, &pcfg, overlap_radius)?;
        Ok((p, clock.elapsed().as_secs_f64()))
    };
    let inlier_radius = cfg.loss_radii().positive;
    let plan = IcpPlan {
        cell: cfg.preprocessing.grid(),
        reach: None,
        iterations: ICP_ITERATIONS,
    };
    let mut out = Vec::with_capacity(dataset.len());
    prefetch(
        dataset.len().div_ceil(bs),
        cfg.training.workers,
        cfg.training.queue,
        make,
        |_, (p, prep)| {
            let mut st = StageTimes::default();
            let o = model.forward_timed(&batch(&p.pyramids, device), Some(&mut st));
            let n = p.indices.len();
            let clock = Instant::now();
            let net = o.head.host_poses();
            let est: Vec<Rigid> = net
                .iter()
                .copied()
                .enumerate()
                .map(|(b, pose)| {
                    let (s, t) = (&p.pyramids[b].levels[0].points, &p.pyramids[n + b].levels[0].points);
                    let clouds = Clouds { src: s, tgt: t, s, t };
                    cfg.register.refine.run(clouds, pose, plan).map_or(pose, |r| r.pose)
                })
                .collect();
            let refine_seconds = clock.elapsed().as_secs_f64();
            let top_k: Vec<Rigid> = (0..n).map(|b| paper_pose(cfg, &o, b)).collect();
            let scored = score(&cfg.evaluation, &p.indices, &est, &p.poses);
            let net_scored = score(&cfg.evaluation, &p.indices, &net, &p.poses);
            let top_k_scored = score(&cfg.evaluation, &p.indices, &top_k, &p.poses);
            let n = n as f64;
            for (b, r) in scored.into_iter().enumerate() {
                let m = &o.head.pairs[b].kept;
                let (sp, tp) = (o.src.host_points(b), o.tgt.host_points(b));
                let (ms, mt) = m.host_indices();
                let s: Vec<[f32; 3]> = ms.iter().map(|&i| sp[i as usize]).collect();
                let t: Vec<[f32; 3]> = mt.iter().map(|&i| tp[i as usize]).collect();
                let w = superreg_kernels::host::floats(m.weights.clone());
                let all = &o.head.pairs[b].all;
                let (all_src, all_tgt) = all.host_indices();
                let weights = all_src
                    .iter()
                    .zip(&all_tgt)
                    .zip(superreg_kernels::host::floats(all.weights.clone()))
                    .map(|((&i, &j), w)| {
                        let d = p.poses[b].apply_f32(&sp[i as usize]);
                        let t = tp[j as usize];
                        let d2: f64 = (0..3).map(|k| (d[k] as f64 - t[k] as f64).powi(2)).sum();
                        (w, d2.sqrt() < inlier_radius)
                    })
                    .collect();
                let labels = &p.src_labels[b];
                out.push(PairRecord {
                    pair_loop: r,
                    index: r.index,
                    est: est[b].to_rows4(),
                    gt: p.poses[b].to_rows4(),
                    rre_deg: r.rre_deg,
                    rte: r.rte,
                    success: r.success,
                    net: net_scored[b],
                    top_k: top_k_scored[b],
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
                        refine: refine_seconds / n,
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
            .get(i, eval_seed(cfg.seed, i))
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

fn mean_times(records: &[PairRecord]) -> PairTimes {
    let n = records.len().max(1) as f64;
    let sum = |f: fn(&PairTimes) -> f64| records.iter().map(|r| f(&r.times)).sum::<f64>() / n;
    PairTimes {
        preprocess: sum(|t| t.preprocess),
        backbone: sum(|t| t.backbone),
        transformer: sum(|t| t.transformer),
        matching: sum(|t| t.matching),
        solve: sum(|t| t.solve),
        refine: sum(|t| t.refine),
    }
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
        "index,rre_deg,rte,success,kept,mean_weight,inlier_ratio,overlap,t_preprocess,t_backbone,t_transformer,t_matching,t_solve,t_refine,net_rre_deg,net_rte,net_success\n",
    );
    for r in records {
        s += &format!(
            "{},{:.6},{:.6},{},{},{:.6},{:.6},{:.4},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{:.6},{}\n",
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
            r.times.solve,
            r.times.refine,
            r.net.rre_deg,
            r.net.rte,
            r.net.success
        );
    }
    s
}

/// Puts the report of `records` of `dataset` together: the dataset's protocol figures, the
/// config's success summary and the mean stage times; `test_split` when they are the config's
/// test split (the 3DMatch benchmark protocol runs on its own pair list only). `pipeline`
/// names where the records' estimates come from (`eval`: `register`'s pipeline).
pub fn assemble(
    cfg: &Config,
    dataset: &dyn PairDataset,
    records: &[PairRecord],
    out: &Path,
    test_split: bool,
    pipeline: &str,
) -> Result<EvalOutput> {
    let Some(section) = &cfg.dataset else {
        anyhow::bail!("dataset: eval needs a [dataset] section in the config");
    };
    let input = ReportInput {
        ctx: cfg.split_context(),
        dataset,
        records,
        out,
        test_split,
    };
    let (protocol, lines) = section.benchmark().report(&input)?;
    let Scores {
        summary,
        network,
        network_top_k,
    } = Scores::of(records, cfg.register.refine.refines());
    let times = mean_times(records);
    let mut table = format!(
        "{} pairs, success at RRE < {} deg and RTE < {}:\nthe network alone (the paper's top-{:.0} % weighted Kabsch): success {:.1} %, mean RRE {:.3} deg, mean RTE {:.4}\nthe pipeline ({}): success {:.1} %, mean RRE {:.3} deg, mean RTE {:.4}\n",
        summary.pairs,
        cfg.evaluation.success_rre_deg,
        cfg.evaluation.success_rte,
        100.0 * cfg.head.filters.top_k_fraction,
        100.0 * network_top_k.success_rate,
        network_top_k.rre_mean,
        network_top_k.rte_mean,
        pipeline,
        100.0 * summary.success_rate,
        summary.rre_mean,
        summary.rte_mean
    );
    if let Some(network) = network {
        table += &format!(
            "the network's own estimates (before ICP): success {:.1} %, mean RRE {:.3} deg, mean RTE {:.4}\n",
            100.0 * network.success_rate,
            network.rre_mean,
            network.rte_mean
        );
    }
    let pair_loop = summarise(&records.iter().map(|r| r.pair_loop).collect::<Vec<_>>());
    table += &format!(
        "validation's pair loop (the pairs as the loader gives them, {}): success {:.1} %, mean RRE {:.3} deg, mean RTE {:.4}\n",
        pipeline_name(cfg),
        100.0 * pair_loop.success_rate,
        pair_loop.rre_mean,
        pair_loop.rte_mean
    );
    table += &lines;
    table += &format!(
        "time per pair (s): preprocessing {:.4}, backbone {:.4}, transformer {:.4}, matching {:.4}, solve {:.4}, refine {:.4}\n",
        times.preprocess, times.backbone, times.transformer, times.matching, times.solve, times.refine
    );
    let json = json!({
        "dataset": cfg.dataset.as_ref().map(|d| d.name()),
        "network_top_k": network_top_k,
        "summary": summary,
        "network_summary": network,
        "pair_loop": pair_loop,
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
