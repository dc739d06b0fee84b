//! The `superreg` Python package's native module (`superreg._superreg`): the Rust crates behind
//! a numpy interface, so a Python user registers, trains and evaluates without shelling out to
//! the binaries. Arrays come in in any layout numpy has (float32 or float64, C or Fortran order,
//! strided views) and go out as new float64 arrays; the GIL is released while Rust computes, so
//! a pool of Python threads runs registrations side by side; every error is a Python exception
//! (`ValueError`, `FileNotFoundError`, `OSError`, `KeyboardInterrupt`), never a Rust panic.

use std::path::PathBuf;
use std::time::Duration;

use numpy::ndarray::{Array1, Array2};
use numpy::{AllowTypeChange, IntoPyArray, PyArray1, PyArray2, PyArrayLikeDyn};
use pyo3::exceptions::{PyFileNotFoundError, PyKeyboardInterrupt, PyOSError, PyTypeError, PyValueError};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use superreg_cli::message;
use superreg_geometry::io::read_cloud as read_file;
use superreg_kernels::precision::Precision;
use superreg_model::inference_device;
use superreg_pipeline::map::outputs::{OutputOptions, check_output_folder, write_outputs};
use superreg_pipeline::map::{Candidates, MapOptions, MapResult, build_map, read_scans};
use superreg_pipeline::refine::Refine;
use superreg_pipeline::register::{RegisterOptions, Registration as Result_, register};
use superreg_train::checkpoint::{self, Checkpoint};
use superreg_train::config::flags::check_precision;
use superreg_train::interrupt::{self, Interrupted};
use superreg_train::job::{EvalRequest, Split, TrainRequest, eval_run, train_run};

/// A Rust error as the Python exception that fits it: a missing file `FileNotFoundError`, other
/// I/O `OSError`, a stop on request `KeyboardInterrupt`, anything else (bad data, a config key)
/// `ValueError`, with the whole message (the file, key or flag named).
fn to_py(e: anyhow::Error) -> PyErr {
    let text = message(&e);
    if e.downcast_ref::<Interrupted>().is_some() {
        return PyKeyboardInterrupt::new_err(text);
    }
    for cause in e.chain() {
        let io =
            cause
                .downcast_ref::<std::io::Error>()
                .or_else(|| match cause.downcast_ref::<superreg_geometry::Error>() {
                    Some(superreg_geometry::Error::Io { source, .. }) => Some(source),
                    _ => None,
                });
        if let Some(io) = io {
            return match io.kind() {
                std::io::ErrorKind::NotFound => PyFileNotFoundError::new_err(text),
                _ => PyOSError::new_err(text),
            };
        }
    }
    PyValueError::new_err(text)
}

/// An `(N, 3)` array-like as points, refused with a `ValueError` naming `what` when it is not
/// `(N, 3)`, has a finite value past f32's range, or fewer than 3 finite points. Rows with a
/// NaN or an infinity are dropped, with a `UserWarning` that counts them.
fn points(py: Python<'_>, what: &str, obj: &Bound<'_, PyAny>) -> PyResult<Vec<[f32; 3]>> {
    // numpy casts complex to float by dropping the imaginary part, with only a warning.
    if let Ok(kind) = obj.getattr("dtype").and_then(|d| d.getattr("kind"))
        && kind.extract::<String>().is_ok_and(|k| k == "c")
    {
        return Err(PyTypeError::new_err(format!(
            "{what}: complex values are not coordinates"
        )));
    }
    let a: PyArrayLikeDyn<'_, f64, AllowTypeChange> = obj.extract()?;
    let v = a.as_array();
    let shape = v.shape();
    if shape.len() != 2 || shape[1] != 3 {
        return Err(PyValueError::new_err(format!(
            "{what}: expected an (N, 3) array of points, got shape {shape:?}"
        )));
    }
    if let Some(x) = v.iter().find(|x| x.is_finite() && x.abs() > f32::MAX as f64) {
        return Err(PyValueError::new_err(format!(
            "{what}: the value {x:e} is past f32's range ({:e}); give the points in other units",
            f32::MAX
        )));
    }
    let pts: Vec<[f32; 3]> = v
        .rows()
        .into_iter()
        .map(|r| [r[0] as f32, r[1] as f32, r[2] as f32])
        .filter(|p| p.iter().all(|c| c.is_finite()))
        .collect();
    if pts.len() < shape[0] {
        let msg = format!(
            "{what}: {} of {} rows have a NaN or an infinity and are left out",
            shape[0] - pts.len(),
            shape[0]
        );
        PyErr::warn(
            py,
            &py.get_type::<pyo3::exceptions::PyUserWarning>(),
            &std::ffi::CString::new(msg).expect("no NUL"),
            1,
        )?;
    }
    if pts.len() < 3 {
        return Err(PyValueError::new_err(format!(
            "{what}: {} finite points of {} rows; at least 3 are needed",
            pts.len(),
            shape[0]
        )));
    }
    Ok(pts)
}

fn matrix(py: Python<'_>, rows: &[[f64; 4]; 4]) -> Py<PyArray2<f64>> {
    Array2::from_shape_fn((4, 4), |(i, k)| rows[i][k])
        .into_pyarray(py)
        .unbind()
}

fn cloud_array(py: Python<'_>, pts: &[[f32; 3]]) -> Py<PyArray2<f64>> {
    Array2::from_shape_fn((pts.len(), 3), |(i, k)| pts[i][k] as f64)
        .into_pyarray(py)
        .unbind()
}

/// A Python object from a JSON value (via the `json` module: dicts, lists, numbers, strings).
fn from_json(py: Python<'_>, v: &serde_json::Value) -> PyResult<Py<PyAny>> {
    let text = serde_json::to_string(v).map_err(|e| PyValueError::new_err(e.to_string()))?;
    Ok(py.import("json")?.call_method1("loads", (text,))?.unbind())
}

/// Reads a point cloud file in any format `inspect` reads (PLY, PCD, XYZ / CSV / TXT, KITTI
/// `.bin`, NPY, `.pth`, OFF sampled on its surface) as an `(N, 3)` float64 array.
#[pyfunction]
fn read_cloud(py: Python<'_>, path: PathBuf) -> PyResult<Py<PyArray2<f64>>> {
    let cloud = py
        .detach(|| read_file(&path, None))
        .map_err(|e| to_py(anyhow::Error::new(e)))?;
    Ok(cloud_array(py, &cloud.points))
}

/// One registration's result (`Model.register`).
#[pyclass(frozen, module = "superreg")]
struct Registration {
    inner: Result_,
}

#[pymethods]
impl Registration {
    /// The 4x4 transform taking the source onto the target (float64), refined if asked.
    #[getter]
    fn transform(&self, py: Python<'_>) -> Py<PyArray2<f64>> {
        matrix(py, &self.inner.transform)
    }
    /// Its 3x3 rotation.
    #[getter]
    fn rotation(&self, py: Python<'_>) -> Py<PyArray2<f64>> {
        let t = &self.inner.transform;
        Array2::from_shape_fn((3, 3), |(i, k)| t[i][k])
            .into_pyarray(py)
            .unbind()
    }
    /// Its translation, shape (3,).
    #[getter]
    fn translation(&self, py: Python<'_>) -> Py<PyArray1<f64>> {
        let t = &self.inner.transform;
        Array1::from_iter((0..3).map(|i| t[i][3])).into_pyarray(py).unbind()
    }
    /// The network's estimate before any refinement, 4x4.
    #[getter]
    fn network_transform(&self, py: Python<'_>) -> Py<PyArray2<f64>> {
        matrix(py, &self.inner.network_transform)
    }
    /// How far the result can be trusted, 0 to 1 (the probability that it is right).
    #[getter]
    fn confidence(&self) -> f64 {
        self.inner.confidence
    }
    /// The confidence is below 0.5.
    #[getter]
    fn likely_wrong(&self) -> bool {
        self.inner.likely_wrong
    }
    /// The kept correspondences' source points, (K, 3), in the source's units and frame.
    #[getter]
    fn source_points(&self, py: Python<'_>) -> Py<PyArray2<f64>> {
        let p: Vec<[f32; 3]> = self.inner.kept_points.iter().map(|(p, _)| *p).collect();
        cloud_array(py, &p)
    }
    /// Their partners on the target, (K, 3), in the target's units and frame.
    #[getter]
    fn target_points(&self, py: Python<'_>) -> Py<PyArray2<f64>> {
        cloud_array(py, &self.inner.kept_targets)
    }
    /// The kept correspondences' weights, (K,).
    #[getter]
    fn weights(&self, py: Python<'_>) -> Py<PyArray1<f64>> {
        Array1::from_iter(self.inner.kept_points.iter().map(|(_, w)| *w as f64))
            .into_pyarray(py)
            .unbind()
    }
    /// ICP's fitness (the share of the source within its last correspondence distance), or
    /// None without refinement.
    #[getter]
    fn icp_fitness(&self) -> Option<f64> {
        self.inner.icp_fitness
    }
    /// What `register --json` prints for the same result: every figure (evidence, inliers,
    /// superpoints, predicted overlap, frame, warnings, stage times) as a dict.
    fn to_dict(&self, py: Python<'_>) -> PyResult<Py<PyAny>> {
        let v = serde_json::to_value(&self.inner).map_err(|e| PyValueError::new_err(e.to_string()))?;
        from_json(py, &v)
    }
    fn __repr__(&self) -> String {
        format!(
            "Registration(confidence={:.3}, likely_wrong={}, correspondences={})",
            self.inner.confidence,
            if self.inner.likely_wrong { "True" } else { "False" },
            self.inner.correspondences
        )
    }
}

/// A trained checkpoint, loaded once, ready to register pairs (`Model(path, precision="f32")`).
#[pyclass(frozen, module = "superreg")]
struct Model {
    ck: Checkpoint,
    path: PathBuf,
}

impl Model {
    /// The checkpoint's registration options with `refine` ("icp", "none", None: the
    /// checkpoint's) and `voxel` applied, each checked.
    fn options(&self, refine: Option<&str>, voxel: Option<f64>) -> PyResult<RegisterOptions> {
        let mut opts = self.ck.register_options();
        match refine {
            None => {}
            Some("icp") => opts.refine = Refine::Icp,
            Some("none") => opts.refine = Refine::None,
            Some(other) => {
                return Err(PyValueError::new_err(format!(
                    "refine: expected None, \"icp\" or \"none\", got {other:?}"
                )));
            }
        }
        if let Some(v) = voxel {
            if !(v.is_finite() && v > 0.0) {
                return Err(PyValueError::new_err(format!(
                    "voxel: must be a finite number above 0, got {v}"
                )));
            }
            opts.voxel = Some(v);
        }
        Ok(opts)
    }
}

#[pymethods]
impl Model {
    #[new]
    #[pyo3(signature = (checkpoint, precision = "f32"))]
    fn new(py: Python<'_>, checkpoint: PathBuf, precision: &str) -> PyResult<Model> {
        let p: Precision = precision
            .parse()
            .map_err(|e: String| PyValueError::new_err(format!("precision: {e}")))?;
        let path = checkpoint.clone();
        let ck = py
            .detach(move || -> anyhow::Result<Checkpoint> {
                let device = inference_device();
                check_precision(Some(p), &device)?;
                let mut ck = checkpoint::load(&checkpoint, &device)?;
                checkpoint::warn_without_calibration(&ck, &checkpoint);
                ck.model = ck.model.with_precision(p);
                ck.config.model.precision = p;
                Ok(ck)
            })
            .map_err(to_py)?;
        Ok(Model { ck, path })
    }

    /// The checkpoint's resolved config, as TOML text.
    #[getter]
    fn config(&self) -> String {
        self.ck.config.to_toml()
    }

    /// The checkpoint file this model was loaded from.
    #[getter]
    fn path(&self) -> PathBuf {
        self.path.clone()
    }

    /// Registers `src` onto `tgt` ((N, 3) array-likes of any float dtype and layout) and returns
    /// a `Registration`; `refine="icp"` refines by ICP (None: the checkpoint's
    /// `[register] refine`), `voxel` resamples both clouds first, in their units. The result
    /// equals `register SRC TGT --checkpoint CKPT --json` on the same points.
    #[pyo3(signature = (src, tgt, refine = None, voxel = None))]
    fn register(
        &self,
        py: Python<'_>,
        src: &Bound<'_, PyAny>,
        tgt: &Bound<'_, PyAny>,
        refine: Option<&str>,
        voxel: Option<f64>,
    ) -> PyResult<Registration> {
        let (s, t) = (points(py, "src", src)?, points(py, "tgt", tgt)?);
        let opts = self.options(refine, voxel)?;
        let ck = &self.ck;
        let inner = py
            .detach(|| register(&ck.config.model_grid(), &ck.model, &inference_device(), &s, &t, &opts))
            .map_err(to_py)?;
        Ok(Registration { inner })
    }

    /// Maps a folder of scans into one cloud as the `map` binary does and returns its result
    /// (`poses.json`'s content: each scan's `file`, `pose` (4x4, scan into map) and `group`,
    /// each pair's fate) as a dict; with `out`, also writes the binary's outputs there.
    /// `sequential` treats the file order as a sequence (neighbours are odometry edges);
    /// past `all_pairs_up_to` scans an unordered folder pairs each scan with its `partners`
    /// best by the network's overlap score; `refine` as in `register`.
    #[pyo3(signature = (folder, out = None, sequential = false, window = 5, all_pairs_up_to = 40, partners = 5, prune_distance = None, refine = None))]
    #[allow(clippy::too_many_arguments)]
    fn map(
        &self,
        py: Python<'_>,
        folder: PathBuf,
        out: Option<PathBuf>,
        sequential: bool,
        window: usize,
        all_pairs_up_to: usize,
        partners: usize,
        prune_distance: Option<f64>,
        refine: Option<&str>,
    ) -> PyResult<Py<PyAny>> {
        if let Some(d) = prune_distance.filter(|d| !(d.is_finite() && *d > 0.0)) {
            return Err(PyValueError::new_err(format!(
                "prune_distance: must be a finite number above 0, got {d}"
            )));
        }
        let opts = MapOptions {
            register: self.options(refine, None)?,
            candidates: Candidates {
                sequential,
                all_pairs_up_to,
                window,
                partners,
            },
            prune_distance,
        };
        let ck = &self.ck;
        let result = py
            .detach(|| -> anyhow::Result<(MapResult, Vec<String>)> {
                if let Some(o) = &out {
                    check_output_folder(&folder, o)?;
                }
                let (scans, warnings) = read_scans(&folder)?;
                let named: Vec<(&str, &[[f32; 3]])> = scans.iter().map(|(n, c)| (n.as_str(), &c.points[..])).collect();
                let map = build_map(&ck.config.model_grid(), &ck.model, &inference_device(), &named, &opts)?;
                if let Some(o) = &out {
                    let clouds: Vec<&superreg_geometry::PointCloud> = scans.iter().map(|(_, c)| c).collect();
                    let written = OutputOptions {
                        voxel: None,
                        colors: false,
                    };
                    write_outputs(o, &map, &clouds, &written)?;
                }
                Ok((map, warnings))
            })
            .map_err(to_py)?;
        let (result, warnings) = result;
        let failed = result.edges.iter().filter_map(|e| e.error.clone());
        for w in warnings.into_iter().chain(failed) {
            let text = std::ffi::CString::new(w).unwrap_or_default();
            PyErr::warn(py, &py.get_type::<pyo3::exceptions::PyUserWarning>(), &text, 1)?;
        }
        let v = serde_json::to_value(&result).map_err(|e| PyValueError::new_err(e.to_string()))?;
        from_json(py, &v)
    }

    fn __repr__(&self) -> String {
        format!("Model({:?})", self.path.display().to_string())
    }
}

/// `--set` strings from a dict of overrides (`{"training.epochs": 3}`): values in TOML syntax,
/// Python strings quoted.
fn overrides(d: Option<&Bound<'_, PyDict>>) -> PyResult<Vec<String>> {
    let Some(d) = d else { return Ok(Vec::new()) };
    let mut out = Vec::new();
    for (k, v) in d.iter() {
        let key: String = k
            .extract()
            .map_err(|_| PyValueError::new_err("overrides: keys must be strings such as \"training.epochs\""))?;
        let value = if let Ok(b) = v.extract::<bool>() {
            b.to_string()
        } else if let Ok(s) = v.extract::<String>() {
            serde_json::to_string(&s).expect("a string serialises")
        } else {
            let json = v.py().import("json")?.call_method1("dumps", (&v,))?;
            json.extract::<String>()?
        };
        out.push(format!("{key}={value}"));
    }
    Ok(out)
}

/// Runs `job` on its own thread with the GIL released, and turns Ctrl-C in Python into a stop
/// at the job's next step boundary (its checkpoint written) and a `KeyboardInterrupt`.
fn interruptible<T: Send + 'static>(
    py: Python<'_>,
    job: impl FnOnce() -> anyhow::Result<T> + Send + 'static,
) -> PyResult<T> {
    interrupt::clear();
    let handle = std::thread::spawn(job);
    while !handle.is_finished() {
        py.detach(|| std::thread::sleep(Duration::from_millis(50)));
        if let Err(e) = py.check_signals() {
            interrupt::request();
            let result = py.detach(|| handle.join());
            return match result {
                Ok(Err(stop)) => Err(to_py(stop)),
                _ => Err(e),
            };
        }
    }
    match handle.join() {
        Ok(r) => r.map_err(to_py),
        Err(_) => Err(PyValueError::new_err(
            "the training thread panicked (a bug: please report it)",
        )),
    }
}

/// Trains a config (a path) into `out` (default `runs/<config name>`) and returns the summary
/// (`summary.json`) as a dict; `overrides` are `--set` values (`{"training.epochs": 3}`),
/// `resume` a run folder to continue, `overwrite` starts over in a folder holding a run.
/// Progress goes to standard error; Ctrl-C stops at the next step with `last.ckpt` written and
/// raises KeyboardInterrupt (resume with `resume=RUN_DIR`).
#[pyfunction]
#[pyo3(signature = (config = None, overrides = None, out = None, resume = None, overwrite = false))]
fn train(
    py: Python<'_>,
    config: Option<PathBuf>,
    overrides: Option<&Bound<'_, PyDict>>,
    out: Option<PathBuf>,
    resume: Option<PathBuf>,
    overwrite: bool,
) -> PyResult<Py<PyAny>> {
    let req = TrainRequest {
        config,
        sets: self::overrides(overrides)?,
        out,
        overwrite,
        resume,
    };
    let (_, summary) = interruptible(py, move || train_run(&req))?;
    from_json(py, &summary)
}

/// Evaluates a checkpoint on a config's benchmark (None: the checkpoint's own config) and
/// returns the report (`report.json`) as a dict; `split` is "test" or "val", `out` the output
/// folder (default beside the checkpoint).
#[pyfunction]
#[pyo3(signature = (config, checkpoint, overrides = None, split = "test", out = None))]
fn evaluate(
    py: Python<'_>,
    config: Option<PathBuf>,
    checkpoint: PathBuf,
    overrides: Option<&Bound<'_, PyDict>>,
    split: &str,
    out: Option<PathBuf>,
) -> PyResult<Py<PyAny>> {
    let split = match split {
        "test" => Split::Test,
        "val" => Split::Val,
        other => {
            return Err(PyValueError::new_err(format!(
                "split: expected \"test\" or \"val\", got {other:?}"
            )));
        }
    };
    let req = EvalRequest {
        config,
        checkpoint,
        sets: self::overrides(overrides)?,
        split,
        out,
        ..EvalRequest::default()
    };
    let e = interruptible(py, move || eval_run(&req))?;
    from_json(py, &e.report)
}

#[pymodule]
fn _superreg(m: &Bound<'_, PyModule>) -> PyResult<()> {
    superreg_cli::keep_freed_memory();
    superreg_cli::logging::init();
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(read_cloud, m)?)?;
    m.add_function(wrap_pyfunction!(train, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    m.add_class::<Model>()?;
    m.add_class::<Registration>()?;
    Ok(())
}
