//! Scoring reconstructions as a library (what `nemosplat eval`, `benchmark` and `calibrate`
//! print): the trajectories of sequences, the benchmark against simple baselines
//! ([`benchmark`]) and the dynamic-mask threshold's calibration ([`calibration`]).

pub mod benchmark;
pub mod calibration;
pub mod eval;

use crate::PipelineError;
use nemosplat_data::Sequence;
use nemosplat_eval::ate::Trajectory;

/// An error of the scoring, one line.
pub(crate) fn invalid(msg: String) -> PipelineError {
    PipelineError::Invalid(msg)
}

/// The camera trajectory (positions and orientations of `world_from_cam`) of a sequence.
pub fn trajectory(seq: &Sequence) -> Option<Trajectory> {
    let poses = seq.poses.as_ref()?;
    let mut t = Trajectory::default();
    for (f, m) in seq.meta.frames.iter().zip(poses) {
        let w = nemosplat_data::poses::invert_rigid(m);
        t.stamps.push(f.stamp);
        t.positions.push([w[0][3], w[1][3], w[2][3]]);
        t.quats_wxyz.push(nemosplat_data::poses::quat_wxyz_of(&w));
    }
    Some(t)
}
