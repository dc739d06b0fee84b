//! How a registration ends: the network's estimate as it is, or refined by a method. A method
//! is a file here and an arm of [`Refine`] (which the config's `[register] refine`,
//! `register --refine` and Python's `refine=` all read); `register`, `eval`'s pair loop and
//! validation call it through [`Refine::run`] and know nothing of the method itself.

use superreg_geometry::transform::Rigid;

pub mod icp;

pub use icp::{ICP_ITERATIONS, IcpPlan};

/// How a registration ends: a method each arm, its code in its own file.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum Refine {
    /// The network's estimate as it is.
    #[default]
    None,
    /// Point-to-plane ICP in two stages ([`icp::refine`]).
    Icp,
}

/// The clouds a refinement reads, in model units: as given (`src`, `tgt`) and on the model's
/// first grid (`s`, `t`; the same clouds where the pair has no finer samples).
#[derive(Debug, Clone, Copy)]
pub struct Clouds<'a> {
    pub src: &'a [[f32; 3]],
    pub tgt: &'a [[f32; 3]],
    pub s: &'a [[f32; 3]],
    pub t: &'a [[f32; 3]],
}

impl Refine {
    /// The method's result from `start` (source into target, model units) with the settings
    /// of `plan`; `None` when the method is no refinement.
    pub fn run(self, clouds: Clouds<'_>, start: Rigid, plan: IcpPlan) -> Option<Refined> {
        match self {
            Refine::None => None,
            Refine::Icp => Some(icp::refine(clouds.src, clouds.tgt, clouds.s, clouds.t, start, plan)),
        }
    }

    /// The method in words, after the network's own inference ("top-k weighted Kabsch, then ICP").
    pub fn describe(self) -> Option<&'static str> {
        match self {
            Refine::None => None,
            Refine::Icp => Some("ICP"),
        }
    }

    /// Whether a registration ends with a refinement, so that its records score the network's
    /// own estimate beside the final one, and a checkpoint trained on the cube's cell of
    /// rotations searches its 24 orientations by the fit each reaches
    /// (the orientation search's verdicts).
    pub fn refines(self) -> bool {
        self != Refine::None
    }
}

/// What a refinement gives: its result, or its start when it made the fit worse.
#[derive(Debug, Clone, Copy)]
pub struct Refined {
    pub pose: Rigid,
    /// The method's fitness at `pose` (the share of the source within its last correspondence distance).
    pub fitness: f64,
    /// The method ran away: it left clearly fewer source points on the target surface (within a cell)
    /// than its start did ([`icp::RUNAWAY`]), so the start is kept.
    pub kept_start: bool,
    /// The share of `s` within a cell of `t` at the start and at the method's own result.
    pub surface: [f64; 2],
}
