//! The registration pipeline: the user's clouds through a trained model, as stages with one
//! job each. [`prepare`] puts a pair in its model frame and on its first grid (the one rule,
//! for training too) and builds the batch; [`frame`] decides the frame of the user's clouds;
//! [`features`] prepares a cloud once (its grid, turns, pyramids and backbone features) for
//! every pair it is in; the model's transformer and head match and solve; [`refine`] ends the estimate by a method of its
//! own file; [`orientation`] and [`confidence`] / [`calibration`] verify it; [`register`] runs
//! the stages for one pair and reports; [`map`] joins many scans into one. The crate knows a
//! trained model only through the model itself, its grid ([`prepare::ModelGrid`]) and
//! [`register::RegisterOptions`], which the training crate reads from a checkpoint.

pub mod calibration;
pub mod confidence;
pub mod density;
pub mod features;
pub mod frame;
pub mod map;
pub mod orientation;
pub mod pictures;
pub mod prepare;
pub mod progress;
pub mod refine;
pub mod register;
