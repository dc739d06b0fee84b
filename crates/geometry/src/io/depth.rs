//! Depth images as point clouds: a 16-bit grayscale PNG of depth readings (0 = none), back-
//! projected through a pinhole camera. RGB-D users keep frames this way (Open3D, the TUM and
//! Redwood sequences, 3DMatch's raw frames), so `register`, `map` and `train` read a folder of
//! them like any other clouds. The camera comes from a JSON file beside the frames, in the form
//! Open3D writes a `PinholeCameraIntrinsic` (`width`, `height`, `intrinsic_matrix`: 9 numbers,
//! column-major), with two keys of ours: `depth_scale` (readings per metre, default 1000:
//! millimetres, as Open3D) and `depth_max` (readings beyond it dropped, metres; default none).

use std::path::{Path, PathBuf};

use crate::cloud::PointCloud;
use crate::error::{Error, ParseError};

/// The names a camera file is looked up by: in the frame's folder, then in its parent (a
/// sequence laid out as `depth/*.png` beside `camera_intrinsic.json`).
pub const CAMERA_FILES: [&str; 2] = ["intrinsic.json", "camera_intrinsic.json"];

/// A pinhole camera and how its depth readings map to metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    /// Readings per unit of the cloud (1000: millimetre readings, metre clouds).
    pub depth_scale: f64,
    /// Farther points are dropped (cloud units).
    pub depth_max: Option<f64>,
}

fn number(v: &serde_json::Value, key: &str) -> Result<f64, ParseError> {
    v.as_f64()
        .filter(|x| x.is_finite())
        .ok_or_else(|| ParseError::field(key, "expected a finite number"))
}

fn size(json: &serde_json::Value, key: &str) -> Result<u32, ParseError> {
    let v = json
        .get(key)
        .ok_or_else(|| ParseError::field(key, "missing (the image's size in pixels)"))?;
    v.as_u64()
        .filter(|&n| (1..=1 << 16).contains(&n))
        .map(|n| n as u32)
        .ok_or_else(|| ParseError::field(key, "expected a whole number of pixels, 1 to 65536"))
}

impl Camera {
    /// Parses a camera file's text.
    pub fn parse(bytes: &[u8]) -> Result<Camera, ParseError> {
        let json: serde_json::Value =
            serde_json::from_slice(bytes).map_err(|e| ParseError::line(e.line(), format!("not valid JSON: {e}")))?;
        let k = json
            .get("intrinsic_matrix")
            .and_then(|m| m.as_array())
            .filter(|m| m.len() == 9)
            .ok_or_else(|| {
                ParseError::field(
                    "intrinsic_matrix",
                    "expected the 3x3 camera matrix as 9 numbers, column-major (fx 0 0 0 fy 0 cx cy 1)",
                )
            })?;
        let k: Vec<f64> = k
            .iter()
            .map(|v| number(v, "intrinsic_matrix"))
            .collect::<Result<_, _>>()?;
        let optional = |key: &str| json.get(key).map(|v| number(v, key)).transpose();
        let camera = Camera {
            width: size(&json, "width")?,
            height: size(&json, "height")?,
            fx: k[0],
            fy: k[4],
            cx: k[6],
            cy: k[7],
            depth_scale: optional("depth_scale")?.unwrap_or(1000.0),
            depth_max: optional("depth_max")?,
        };
        if !(camera.fx > 0.0 && camera.fy > 0.0) {
            return Err(ParseError::field(
                "intrinsic_matrix",
                format!("focal lengths must be positive, got fx {} fy {}", camera.fx, camera.fy),
            ));
        }
        if camera.depth_scale <= 0.0 {
            return Err(ParseError::field(
                "depth_scale",
                "must be positive (readings per metre)",
            ));
        }
        if camera.depth_max.is_some_and(|m| m <= 0.0) {
            return Err(ParseError::field("depth_max", "must be positive"));
        }
        Ok(camera)
    }

    /// The camera file of a depth frame: [`CAMERA_FILES`] in its folder, then in the folder
    /// above; an error naming where it looked.
    pub fn for_frame(frame: &Path) -> Result<(Camera, PathBuf), Error> {
        let folder = frame.parent().unwrap_or(Path::new("."));
        let places: Vec<PathBuf> = [Some(folder), folder.parent()]
            .into_iter()
            .flatten()
            .flat_map(|d| CAMERA_FILES.map(|name| d.join(name)))
            .collect();
        let Some(found) = places.iter().find(|p| p.is_file()) else {
            let looked: Vec<String> = places.iter().map(|p| p.display().to_string()).collect();
            return Err(ParseError::whole(format!(
                "a PNG is read as a 16-bit depth image and needs its camera; none found at {} \
                 (JSON: width, height, intrinsic_matrix, optional depth_scale and depth_max)",
                looked.join(", ")
            ))
            .in_file(frame));
        };
        let bytes = super::read_bytes(found)?;
        let camera = Camera::parse(&bytes).map_err(|e| e.in_file(found))?;
        Ok((camera, found.clone()))
    }
}

/// The depth readings of a 16-bit grayscale PNG, row by row, with its width and height.
pub fn decode(bytes: &[u8]) -> Result<(Vec<u16>, u32, u32), ParseError> {
    // Deflate expands at most 1032-fold: a header claiming more pixels than the file's bytes
    // can hold is refused before anything that size is allocated.
    let bound = bytes.len().saturating_mul(1032).saturating_add(1 << 16);
    let mut decoder = png::Decoder::new(std::io::Cursor::new(bytes));
    decoder.set_limits(png::Limits { bytes: bound });
    decoder.set_transformations(png::Transformations::IDENTITY);
    let mut reader = decoder
        .read_info()
        .map_err(|e| ParseError::whole(format!("not a readable PNG: {e}")))?;
    let info = reader.info();
    let (width, height) = (info.width, info.height);
    if info.bit_depth != png::BitDepth::Sixteen || info.color_type != png::ColorType::Grayscale {
        return Err(ParseError::whole(format!(
            "a depth image must be 16-bit grayscale, this one is {:?}-bit {:?}",
            info.bit_depth as u8, info.color_type
        )));
    }
    let need = 2 * width as usize * height as usize;
    if need > bound {
        return Err(ParseError::whole(format!(
            "the header claims {width} x {height} pixels, more than the file's {} bytes can hold",
            bytes.len()
        )));
    }
    let mut buf = vec![0u8; reader.output_buffer_size().unwrap_or(need).max(need)];
    let frame = reader
        .next_frame(&mut buf)
        .map_err(|e| ParseError::whole(format!("PNG data: {e}")))?;
    let depth = buf[..frame.buffer_size().min(need)]
        .chunks_exact(2)
        .map(|b| u16::from_be_bytes([b[0], b[1]]))
        .collect();
    Ok((depth, width, height))
}

/// Back-projects a depth PNG through `camera`: `z = d / depth_scale`, `x = (u - cx) z / fx`,
/// `y = (v - cy) z / fy` (x right, y down, z forward); pixels without a reading, or beyond
/// `depth_max`, give no point.
pub fn parse(bytes: &[u8], camera: &Camera) -> Result<PointCloud, ParseError> {
    let (depth, width, height) = decode(bytes)?;
    if (width, height) != (camera.width, camera.height) {
        return Err(ParseError::whole(format!(
            "the image is {width} x {height} pixels, its camera file says {} x {}",
            camera.width, camera.height
        )));
    }
    let mut points = Vec::new();
    for (i, &d) in depth.iter().enumerate() {
        let z = d as f64 / camera.depth_scale;
        if d == 0 || camera.depth_max.is_some_and(|m| z > m) {
            continue;
        }
        let (u, v) = ((i % width as usize) as f64, (i / width as usize) as f64);
        points.push([
            ((u - camera.cx) * z / camera.fx) as f32,
            ((v - camera.cy) * z / camera.fy) as f32,
            z as f32,
        ]);
    }
    Ok(PointCloud {
        points,
        normals: None,
        intensity: None,
        colors: None,
    })
}

/// Encodes 16-bit depth readings as a grayscale PNG (tests, fuzz seeds, users' conversions).
pub fn encode(depth: &[u16], width: u32, height: u32) -> Vec<u8> {
    let mut out = Vec::new();
    let mut encoder = png::Encoder::new(&mut out, width, height);
    encoder.set_color(png::ColorType::Grayscale);
    encoder.set_depth(png::BitDepth::Sixteen);
    let data: Vec<u8> = depth.iter().flat_map(|d| d.to_be_bytes()).collect();
    let mut writer = encoder.write_header().expect("writing to memory");
    writer.write_image_data(&data).expect("writing to memory");
    writer.finish().expect("writing to memory");
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    const CAMERA: &str = r#"{"width": 4, "height": 3, "intrinsic_matrix": [2, 0, 0, 0, 2, 0, 1.5, 1, 1]}"#;

    #[test]
    fn back_projects_each_reading_through_the_pinhole() {
        let camera = Camera::parse(CAMERA.as_bytes()).unwrap();
        assert_eq!((camera.fx, camera.cy, camera.depth_scale), (2.0, 1.0, 1000.0));
        let mut depth = vec![0u16; 12];
        depth[0] = 1000; // u 0, v 0 at 1 m
        depth[7] = 2500; // u 3, v 1 at 2.5 m
        let cloud = parse(&encode(&depth, 4, 3), &camera).unwrap();
        assert_eq!(cloud.points.len(), 2);
        assert_eq!(cloud.points[0], [-0.75, -0.5, 1.0]);
        assert_eq!(cloud.points[1], [(1.5 * 2.5 / 2.0) as f32, 0.0, 2.5]);
        let far = Camera {
            depth_max: Some(2.0),
            ..camera
        };
        assert_eq!(parse(&encode(&depth, 4, 3), &far).unwrap().points.len(), 1);
    }

    #[test]
    fn wrong_images_and_cameras_are_named() {
        let camera = Camera::parse(CAMERA.as_bytes()).unwrap();
        let e = parse(&encode(&[0; 6], 3, 2), &camera).unwrap_err();
        assert!(e.message.contains("3 x 2 pixels, its camera file says 4 x 3"), "{e}");
        assert!(
            parse(b"not a png", &camera)
                .unwrap_err()
                .message
                .contains("not a readable PNG")
        );
        let mut eight = Vec::new();
        {
            let mut enc = png::Encoder::new(&mut eight, 4, 3);
            enc.set_color(png::ColorType::Rgb);
            enc.set_depth(png::BitDepth::Eight);
            enc.write_header().unwrap().write_image_data(&[0; 36]).unwrap();
        }
        assert!(parse(&eight, &camera).unwrap_err().message.contains("16-bit grayscale"));
        for (text, field) in [
            (r#"{"width": 4, "height": 3}"#, "intrinsic_matrix"),
            (r#"{"height": 3, "intrinsic_matrix": [2,0,0,0,2,0,1,1,1]}"#, "width"),
            (
                r#"{"width": 4, "height": 3, "intrinsic_matrix": [0,0,0,0,2,0,1,1,1]}"#,
                "intrinsic_matrix",
            ),
            (
                r#"{"width": 4, "height": 3, "intrinsic_matrix": [2,0,0,0,2,0,1,1,1], "depth_scale": -1}"#,
                "depth_scale",
            ),
        ] {
            let e = Camera::parse(text.as_bytes()).unwrap_err();
            assert_eq!(e.location, crate::error::Location::Field(field.into()), "{text}: {e}");
        }
    }

    #[test]
    fn a_frame_finds_its_camera_beside_it_or_above() {
        let dir = std::env::temp_dir().join(format!("superreg-depth-{}", std::process::id()));
        std::fs::create_dir_all(dir.join("depth")).unwrap();
        let frame = dir.join("depth/00000.png");
        std::fs::write(&frame, encode(&[1000; 12], 4, 3)).unwrap();
        let e = Camera::for_frame(&frame).unwrap_err().to_string();
        assert!(
            e.contains("needs its camera") && e.contains("camera_intrinsic.json"),
            "{e}"
        );
        std::fs::write(dir.join("camera_intrinsic.json"), CAMERA).unwrap();
        let cloud = super::super::read_cloud(&frame, None).unwrap();
        assert_eq!(cloud.points.len(), 12);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_real_frames_give_a_room() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/data/rgbd/depth");
        let Ok(bytes) = std::fs::read(dir.join("00000.png")) else {
            assert!(std::env::var_os("CI").is_none(), "CI needs ../shared/data/rgbd");
            return;
        };
        let camera = Camera {
            width: 640,
            height: 480,
            fx: 525.0,
            fy: 525.0,
            cx: 319.5,
            cy: 239.5,
            depth_scale: 1000.0,
            depth_max: None,
        };
        let cloud = parse(&bytes, &camera).unwrap();
        // About 267k valid pixels a frame, a room a few metres deep.
        assert!(
            (200_000..=307_200).contains(&cloud.points.len()),
            "{}",
            cloud.points.len()
        );
        let z: Vec<f32> = cloud.points.iter().map(|p| p[2]).collect();
        assert!(z.iter().all(|&z| z > 0.2 && z < 10.0));
    }
}
