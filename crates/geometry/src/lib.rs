//! Geometry of point cloud registration without tensors: the point cloud type, rigid
//! transforms, voxel grids, kd-tree neighbourhoods, the reference (f64) Kabsch solver, ICP,
//! overlap, the benchmarks' metrics and every file format superreg reads or writes.

pub mod cloud;
pub mod error;
pub mod frames;
pub mod fuzz;
pub mod horn;
pub mod icp;
pub mod io;
pub mod kabsch;
pub mod kernel_points;
pub mod mesh;
pub mod metrics;
pub mod neighbors;
pub mod overlap;
pub mod pose_graph;
pub mod ransac;
pub mod scale;
pub mod transform;
pub mod voxel;

pub use cloud::{Bounds, PointCloud};
pub use error::{Error, Location, ParseError};
pub use kabsch::weighted_kabsch;
pub use transform::Rigid;
