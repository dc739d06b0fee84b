//! Entry points for fuzzing the readers: one function a target, each parsing arbitrary bytes
//! and checking what a successful parse promises (every attribute as long as the points, mesh
//! indices in range). A crash is a panic. The coverage-guided targets under `fuzz/` call these
//! by name, and so does the corpus replay test on stable, so an input the fuzzer once broke us
//! with stays a test wherever the suite runs.

use std::alloc::{GlobalAlloc, Layout, System};
use std::io::Write;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use crate::cloud::PointCloud;
use crate::io::{self, Format};

/// The targets by name: the folder of their corpus under `fuzz/corpus`.
pub const TARGETS: [&str; 13] = [
    "ply",
    "pcd",
    "text",
    "kitti_bin",
    "npy",
    "pth",
    "off",
    "pickle",
    "log",
    "info",
    "overlap",
    "lzf",
    "depth",
];

/// Runs the target `name` on `data`; panics on an unknown name or on a broken promise.
pub fn run(name: &str, data: &[u8]) {
    match name {
        "ply" => cloud(data, Format::Ply),
        "pcd" => cloud(data, Format::Pcd),
        "text" => cloud(data, Format::Text),
        "kitti_bin" => cloud(data, Format::KittiBin),
        "npy" => npy(data),
        "pth" => cloud(data, Format::Pth),
        "off" => off(data),
        "pickle" => {
            let _ = io::pickle::parse(data);
        }
        "log" => {
            let _ = io::threedmatch::parse_log(data);
        }
        "info" => {
            let _ = io::threedmatch::parse_info(data);
        }
        "overlap" => {
            let _ = io::threedmatch::parse_overlap(data);
        }
        "lzf" => lzf(data),
        "depth" => depth(data),
        other => panic!("no fuzz target `{other}`; the targets are {TARGETS:?}"),
    }
}

fn cloud(data: &[u8], format: Format) {
    if let Ok(c) = io::parse_cloud(data, format) {
        check_cloud(&c);
    }
}

/// Every attribute the cloud has is one value a point.
pub fn check_cloud(c: &PointCloud) {
    let n = c.points.len();
    assert!(c.normals.as_ref().is_none_or(|v| v.len() == n), "normals' length");
    assert!(c.intensity.as_ref().is_none_or(|v| v.len() == n), "intensities' length");
    assert!(c.colors.as_ref().is_none_or(|v| v.len() == n), "colours' length");
}

fn npy(data: &[u8]) {
    if let Ok(a) = io::npy::parse_array(data) {
        let count: usize = a.shape.iter().product();
        assert_eq!(a.data.len(), count, "an array holds its shape's count");
        if let Ok(points) = a.to_points() {
            assert_eq!(points.len(), a.shape[0]);
        }
    }
}

/// The mesh parse, and its surface sample on a small count (the reader's own 100,000 samples
/// would make every input slow without reaching more code).
fn off(data: &[u8]) {
    if let Ok(mesh) = io::off::parse(data) {
        let nv = mesh.vertices.len();
        assert!(
            mesh.triangles.iter().flatten().all(|&v| (v as usize) < nv),
            "every index names a vertex"
        );
        if let Ok(c) = crate::mesh::sample_surface(&mesh, 64, 0) {
            check_cloud(&c);
        }
    }
}

/// A PNG decoded as depth readings, one a pixel, and back-projected through a camera of its size.
fn depth(data: &[u8]) {
    if let Ok((d, width, height)) = io::depth::decode(data) {
        assert_eq!(d.len(), width as usize * height as usize, "one reading a pixel");
        let camera = io::depth::Camera {
            width,
            height,
            fx: 500.0,
            fy: 500.0,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
            depth_scale: 1000.0,
            depth_max: None,
        };
        let c = io::depth::parse(data, &camera).expect("a decodable image back-projects");
        assert!(c.points.len() <= d.len());
    }
}

/// The first four bytes say the expected output length (bounded, as PCD's header bounds it).
fn lzf(data: &[u8]) {
    let Some((head, body)) = data.split_first_chunk::<4>() else {
        return;
    };
    let expected = (u32::from_le_bytes(*head) as usize) % (1 << 20);
    if let Ok(out) = io::lzf::decompress(body, expected, 0) {
        assert_eq!(out.len(), expected, "LZF output of the promised length");
    }
}

/// The allocation an input may cause beyond its own size.
pub const HEADROOM: usize = 256 << 20;

/// A global allocator for fuzzing binaries and tests: the system's, counting live bytes, that
/// refuses (returns null, so the process aborts with the size asked) an allocation taking them
/// past the limit [`within_limit`] sets. libFuzzer's own `-malloc_limit_mb` needs a sanitizer's
/// allocator; this needs none.
pub struct LimitedAlloc;

static LIVE: AtomicUsize = AtomicUsize::new(0);
static LIMIT: AtomicUsize = AtomicUsize::new(usize::MAX);
/// What runs under the limit, named on stderr when it breaks it.
static CURRENT: Mutex<String> = Mutex::new(String::new());

unsafe impl GlobalAlloc for LimitedAlloc {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        let live = LIVE.fetch_add(layout.size(), Ordering::Relaxed) + layout.size();
        if live > LIMIT.load(Ordering::Relaxed) {
            LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
            if let Ok(what) = CURRENT.try_lock() {
                let _ = std::io::stderr().write_all(what.as_bytes());
            }
            return std::ptr::null_mut();
        }
        // SAFETY: the layout is the caller's, passed on unchanged.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size(), Ordering::Relaxed);
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

/// Runs `f` with at most `input + HEADROOM` bytes allocated beyond what is live now (under
/// [`LimitedAlloc`]; without it, no limit), `what` naming the input if it breaks that.
pub fn within_limit<R>(input: usize, what: &dyn Fn() -> String, f: impl FnOnce() -> R) -> R {
    *CURRENT.lock().unwrap_or_else(|e| e.into_inner()) =
        format!("{} asks for more than 256 MiB beyond its {input} bytes\n", what());
    LIMIT.store(LIVE.load(Ordering::Relaxed) + input + HEADROOM, Ordering::Relaxed);
    let r = f();
    LIMIT.store(usize::MAX, Ordering::Relaxed);
    r
}

/// Small valid files of every variant a target reads: the seeds of its corpus (`scripts/fuzz.sh`
/// writes them out; the replay test mutates them in memory).
pub fn seeds(name: &str) -> Vec<Vec<u8>> {
    use crate::io::npy::{Array, Dtype};
    use crate::io::pickle::Value;
    use crate::io::{kitti, lzf, npy, pcd, pickler, ply, text};
    let full = PointCloud {
        points: vec![[1.0, -2.5, 3.0e-7], [0.1, 7.0, 1.0 / 3.0], [-1.0e3, 7.25, 0.2]],
        normals: Some(vec![[0.0, 0.0, 1.0], [0.6, 0.8, 0.0], [-1.0, 0.0, 0.0]]),
        intensity: Some(vec![0.5, 1.0e-3, 4095.0]),
        colors: Some(vec![[255, 0, 17], [1, 128, 254], [0, 0, 0]]),
    };
    let bare = PointCloud::from_points(full.points.clone());
    let s = |t: &str| t.as_bytes().to_vec();
    let array = |shape: Vec<usize>| {
        let n = shape.iter().product::<usize>();
        Array {
            shape,
            data: (0..n).map(|i| i as f64 * 0.5 - 1.0).collect(),
        }
    };
    match name {
        "ply" => vec![
            ply::to_bytes(&full),
            ply::to_bytes(&bare),
            s(
                "ply\nformat ascii 1.0\ncomment seed\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0 255 0 0\n1 0 0 0 255 0\n0 1 0 0 0 255\n3 0 1 2\n",
            ),
            {
                let mut b = s(
                    "ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty double x\nproperty double y\nproperty double z\nproperty float intensity\nend_header\n",
                );
                for (xyz, i) in [([1.0f64, 2.0, 3.0], 0.5f32), ([-4.0, 5.0, 6.5], 0.25)] {
                    xyz.iter().for_each(|v| b.extend_from_slice(&v.to_be_bytes()));
                    b.extend_from_slice(&i.to_be_bytes());
                }
                b
            },
        ],
        "pcd" => {
            let binary = pcd::to_bytes(&full);
            // binary_compressed: each field's column in turn, as LZF literal runs.
            let raw = bare_columns(&full.points);
            let stream = lzf::literal_stream(&raw);
            let mut xyz_only = s(
                "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA binary_compressed\n",
            );
            xyz_only.extend_from_slice(&(stream.len() as u32).to_le_bytes());
            xyz_only.extend_from_slice(&(raw.len() as u32).to_le_bytes());
            xyz_only.extend_from_slice(&stream);
            vec![
                binary,
                pcd::to_bytes(&bare),
                xyz_only,
                s(
                    "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z rgb intensity\nSIZE 4 4 4 4 4\nTYPE F F F U F\nCOUNT 1 1 1 1 1\nWIDTH 2\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA ascii\n1 2 3 16711680 0.5\n-1 0 9.5 255 1\n",
                ),
                s(
                    "VERSION .7\nFIELDS x y z hist\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 3\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n1 2 3 0.1 0.2 0.3\n",
                ),
            ]
        }
        "text" => vec![
            text::to_bytes(&full),
            text::to_csv(&full),
            text::to_bytes(&bare),
            s("x,y,z,intensity\n1,2,3,0.5\n4,5,6,0.25\n"),
            s("1;2;3\n4;5;6\n"),
            s("# comment\n1 2 3\n4 5 6 7 8 9\n"),
        ],
        "kitti_bin" => vec![kitti::to_bytes(&full), kitti::to_bytes(&bare)],
        "npy" => vec![
            npy::cloud_to_bytes(&bare, Dtype::F32),
            npy::cloud_to_bytes(&full, Dtype::F64),
            npy::to_bytes(&[2, 6], &array(vec![2, 6]).data, Dtype::F64),
            fortran_big_endian_v2(),
        ],
        "pth" => vec![
            pickler::torch_legacy(&Value::Array(array(vec![3, 3]))),
            pickler::torch_legacy(&Value::Dict(vec![(
                Value::Str("points".into()),
                Value::Array(array(vec![2, 3])),
            )])),
        ],
        "off" => vec![
            s("OFF\n4 2 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n3 0 1 2\n4 0 1 2 3\n"),
            s("OFF4 1 0\n0 0 0\n1 0 0\n0 1 0\n0 0 1\n3 0 1 3 # tail\n"),
            s("OFF\n3 0 0\n0 0 0\n1 2 3\n4 5 6\n"),
        ],
        "pickle" => vec![pickler::to_bytes(&Value::Dict(vec![
            (
                Value::Str("src".into()),
                Value::List(vec![Value::Str("a/cloud_bin_0.pth".into())]),
            ),
            (
                Value::Str("tgt".into()),
                Value::List(vec![Value::Str("a/cloud_bin_1.pth".into())]),
            ),
            (
                Value::Str("rot".into()),
                Value::List(vec![Value::Array(array(vec![3, 3]))]),
            ),
            (
                Value::Str("trans".into()),
                Value::List(vec![Value::Array(array(vec![3, 1]))]),
            ),
            (Value::Str("overlap".into()), Value::List(vec![Value::Float(0.25)])),
            (
                Value::Str("n".into()),
                Value::Tuple(vec![
                    Value::Int(-7),
                    Value::Int(1 << 40),
                    Value::None,
                    Value::Bool(true),
                ]),
            ),
        ]))],
        "log" => vec![s(
            "0 1 60\n1 0 0 0.5\n0 1 0 0\n0 0 1 -2\n0 0 0 1\n2 5 60\n 0.8 -0.6 0 0\n0.6 0.8 0 1\n0 0 1 0\n0 0 0 1\n",
        )],
        "info" => vec![s(&format!("0 1 60\n{}", "1 0 0 0 0 0\n".repeat(6)))],
        "overlap" => vec![s("0 1 0.75\n0,2,0.3\n")],
        "lzf" => {
            let data = b"abcabcabcabcabcabcabc the seed of an LZF block".to_vec();
            let mut seed = (data.len() as u32).to_le_bytes().to_vec();
            seed.extend_from_slice(&lzf::literal_stream(&data));
            // A back-reference: 3 literals, then 7 + 0 + 2 bytes copied from 2 + 1 back.
            let mut backref = 12u32.to_le_bytes().to_vec();
            backref.extend_from_slice(&[2, b'x', b'y', b'z', 7 << 5, 0, 2]);
            vec![seed, backref]
        }
        "depth" => {
            let ramp: Vec<u16> = (0..48).map(|i| 400 + 97 * i).collect();
            vec![
                io::depth::encode(&ramp, 8, 6),
                io::depth::encode(&[0, 1000, 65535, 0], 2, 2),
            ]
        }
        other => panic!("no fuzz target `{other}`; the targets are {TARGETS:?}"),
    }
}

/// x, then y, then z of every point, as binary_compressed PCD lays out its fields.
fn bare_columns(points: &[[f32; 3]]) -> Vec<u8> {
    (0..3)
        .flat_map(|k| points.iter().flat_map(move |p| p[k].to_le_bytes()))
        .collect()
}

/// A version-2 `.npy` of a big-endian float64 (2, 3) array in Fortran order.
fn fortran_big_endian_v2() -> Vec<u8> {
    let mut header = "{'descr': '>f8', 'fortran_order': True, 'shape': (2, 3), }".to_string();
    while !(12 + header.len() + 1).is_multiple_of(64) {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x02\x00".to_vec();
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in [1.0f64, 4.0, 2.0, 5.0, 3.0, 6.0] {
        out.extend_from_slice(&v.to_be_bytes());
    }
    out
}

/// Numbers a header may lie with: the integer limits and their neighbours, counts past any
/// file, values past f32's range.
pub const LIES: [&str; 12] = [
    "18446744073709551615",
    "18446744073709551616",
    "9223372036854775807",
    "4294967295",
    "4294967296",
    "99999999999",
    "0",
    "-1",
    "1e30",
    "1e39",
    "nan",
    "inf",
];

/// One mutant of `seed`: one to three of the byte-level edits libFuzzer starts with (bit flips,
/// bytes set, slices cut, copied or inserted, the file truncated, little-endian words set to
/// their extremes) or a run of digits replaced by one of the [`LIES`].
pub fn mutate(seed: &[u8], rng: &mut impl rand::Rng) -> Vec<u8> {
    let mut b = seed.to_vec();
    for _ in 0..rng.random_range(1..=3) {
        let n = b.len();
        let at = if n == 0 { 0 } else { rng.random_range(0..n) };
        match rng.random_range(0..8) {
            0 if n > 0 => b[at] ^= 1 << rng.random_range(0..8),
            1 if n > 0 => b[at] = [0, 0xff, 0x7f, 0x80, rng.random()][rng.random_range(0..5)],
            2 => {
                let digits: Vec<usize> = (0..n).filter(|&i| b[i].is_ascii_digit()).collect();
                if let Some(&i) = digits.get(rng.random_range(0..digits.len().max(1))) {
                    let (mut s, mut e) = (i, i);
                    while s > 0 && b[s - 1].is_ascii_digit() {
                        s -= 1;
                    }
                    while e < n && b[e].is_ascii_digit() {
                        e += 1;
                    }
                    let lie = LIES[rng.random_range(0..LIES.len())].as_bytes();
                    b.splice(s..e, lie.iter().copied());
                }
            }
            3 => b.truncate(at),
            4 => {
                let extra: Vec<u8> = (0..rng.random_range(1..=8)).map(|_| rng.random()).collect();
                b.splice(at..at, extra);
            }
            5 if n > 0 => {
                let len = rng.random_range(1..=(n - at).min(64));
                let copy = b[at..at + len].to_vec();
                let to = rng.random_range(0..=n);
                b.splice(to..to, copy);
            }
            6 if n > 0 => {
                let len = rng.random_range(1..=(n - at).min(64));
                b.drain(at..at + len);
            }
            7 if n >= 8 => {
                let word: [u8; 8] =
                    [u64::MAX, u32::MAX as u64, i64::MAX as u64, 1 << 40][rng.random_range(0..4)].to_le_bytes();
                let len = if rng.random() { 8 } else { 4 };
                let at = at.min(n - len);
                b[at..at + len].copy_from_slice(&word[..len]);
            }
            _ => {}
        }
    }
    b
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_target_runs_and_unknown_names_are_refused() {
        for name in TARGETS {
            run(name, b"");
            run(name, b"\x00\x01garbage\n1 2 3\n");
        }
        let e = std::panic::catch_unwind(|| run("nope", b"")).unwrap_err();
        assert!(e.downcast_ref::<String>().unwrap().contains("no fuzz target `nope`"));
        let e = std::panic::catch_unwind(|| seeds("nope")).unwrap_err();
        assert!(e.downcast_ref::<String>().unwrap().contains("no fuzz target `nope`"));
    }

    /// Every seed is a valid file of its target, so the fuzzer starts inside the format.
    #[test]
    fn every_seed_parses() {
        for name in TARGETS {
            for (k, seed) in seeds(name).iter().enumerate() {
                let ok = match name {
                    "ply" => io::parse_cloud(seed, Format::Ply).is_ok(),
                    "pcd" => io::parse_cloud(seed, Format::Pcd).is_ok(),
                    "text" => io::parse_cloud(seed, Format::Text).is_ok(),
                    "kitti_bin" => io::parse_cloud(seed, Format::KittiBin).is_ok(),
                    "npy" => io::npy::parse_array(seed).is_ok(),
                    "pth" => io::parse_cloud(seed, Format::Pth).is_ok(),
                    "off" => io::off::parse(seed).is_ok(),
                    "pickle" => io::pickle::parse(seed).is_ok(),
                    "log" => io::threedmatch::parse_log(seed).is_ok(),
                    "info" => io::threedmatch::parse_info(seed).is_ok(),
                    "overlap" => io::threedmatch::parse_overlap(seed).is_ok(),
                    "lzf" => {
                        let expected = u32::from_le_bytes(seed[..4].try_into().unwrap()) as usize;
                        io::lzf::decompress(&seed[4..], expected, 0).is_ok()
                    }
                    "depth" => io::depth::decode(seed).is_ok(),
                    _ => unreachable!(),
                };
                assert!(ok, "seed {k} of `{name}` does not parse");
            }
        }
        let npy = io::npy::parse_array(&fortran_big_endian_v2()).unwrap();
        assert_eq!(npy.data, vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    }
}
