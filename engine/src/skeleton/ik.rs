//! Per-frame global inverse kinematics: the subject's skeleton fitted to one frame of labelled markers by
//! a weighted least-squares Levenberg-Marquardt over the root position and every joint's rotation.
//!
//! # Parameters and the multiplicative update
//!
//! The root has 6 parameters (a world translation and a rotation increment), a ball joint 3, a hinge 1 (its
//! angle about its axis), a fixed joint none. Rotations are updated on the right,
//! `q <- q * exp(delta)` with `delta` in the joint's own segment frame, so the world axis of parameter `i`
//! of joint `k` is column `i` of joint `k`'s world rotation and, for every point `x` carried by a segment
//! below `k`, `dx / d delta_i = axis_world x (x - joint_k)`. Those analytic columns fill the Jacobian; each
//! marker touches only its ancestors' parameters (at most about 20 of the ~50), so the normal equations
//! are accumulated marker by marker in `O(chain^2)` and solved by an in-place dense Cholesky on
//! preallocated buffers (no allocation per iteration).
//!
//! Bone lengths are constant by construction: the pose is a root position plus rotations, and forward
//! kinematics only ever applies the subject's fixed offsets.
//!
//! # Cost
//!
//! `sum_m w_m |x_m - o_m|^2` over the markers that are present (a missing marker drops out)
//! `+ sum_t w_t |p_t - target_t|^2` over the joint targets
//! `+ w_floor sum_e min(0, z_e - floor)^2` over the end effectors (and extra floor points)
//! `+ w_prior sum_b |log q_b|^2` over the ball joints.
//!
//! - The **floor** is a one-sided penalty: a point below the floor gets the residual
//!   `sqrt(w_floor) (z - floor)`, a point above gets none (the squared hinge is C1, so Gauss-Newton on it
//!   converges; the active set is re-read at every iteration). With `w_floor` = 1e4 x a marker the
//!   remaining violation is about 1e-4 of the marker pull; the solver then lifts the root by whatever is
//!   left (a few micrometres at most) so no end effector ends below the floor, exactly.
//! - The **start prior** (with a warm start only; 1e-6 m^2 per rad^2) pulls every joint towards its
//!   rotation in the start pose, so a joint whose markers all dropped out stays where it was instead of
//!   drifting to the rest pose; it is three orders of magnitude under what a seen joint's markers weigh.
//! - The **rest prior** is tiny (1e-7 m^2 per rad^2 by default: one radian away from rest costs as much as
//!   a 0.3 mm marker error). It changes nothing the markers determine (bias of order 1e-7 rad) but fixes
//!   the directions they do not: the split of a twist between a segment without markers and its child
//!   (spine and chest, neck and head), and the twist of a segment carrying one marker (clavicle, wrist)
//!   about the line to it. Minimum norm splits such a twist evenly, and keeps the solution independent of
//!   the history of warm starts (plain damping would let it drift).
//!
//! # Joint limits: projection, with an active set
//!
//! Limits are bounds handled by projection after each step (a hinge angle is clamped into
//! `min..=max`, a ball rotation longer than `max_angle_rad` is shortened to it). A hinge sitting on a bound
//! whose gradient points out of the range is frozen for the step (its row of the normal equations
//! replaced by the identity), so the other joints are solved knowing it cannot move (projected Newton,
//! Bertsekas 1982). Projection rather than a barrier: a barrier pushes every joint near a limit away from
//! it (a knee at full extension in stance, which the walk has, would come out bent), and it stiffens the
//! problem; projection is exact, costs nothing and leaves interior solutions untouched.
//!
//! # Initial pose (cold start)
//!
//! [`initial_pose`]: the seed's per-limb rotation extended to 3 DOF. Down the tree, each segment's world
//! rotation is the absolute orientation (Kabsch, SVD of the cross-covariance) of its markers' offsets to
//! their observed positions about the joint centre already placed by its parent (bone lengths kept); the
//! local rotation is `parent^-1 * child`, projected onto the joint's kind. A segment with one marker turns
//! by the smallest rotation that points it at that marker; one with none uses the markers of its nearest
//! descendants that have some (the spine from the chest's). The root is a free Kabsch fit of the pelvis
//! markers (of every marker, in the rest pose, if the pelvis has fewer than three).

use nalgebra::{DMatrix, DVector, Isometry3, Matrix3, Point3, Translation3, Unit, UnitQuaternion, Vector3};

use super::model::{JointKind, SkeletonPose, Subject};

/// Relative decrease of the cost under which LM stops.
const RELATIVE_GAIN: f64 = 1e-6;

/// Why the IK refused or failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum IkError {
    /// The subject's skeleton or markers break an invariant.
    #[error("invalid subject: {0}")]
    InvalidSubject(String),
    /// `observed` (or the weights) has the wrong length.
    #[error("{what}: {got} values given, the subject has {expected} markers; pass one entry per subject marker (None for a missing one)")]
    WrongCount {
        /// Which input.
        what: &'static str,
        /// Markers of the subject.
        expected: usize,
        /// Entries given.
        got: usize,
    },
    /// A marker position is NaN or infinite.
    #[error("marker {index} ({name}) is not finite; pass None for a marker that was not seen")]
    NonFiniteMarker {
        /// Marker index.
        index: usize,
        /// Marker name.
        name: String,
    },
    /// A weight is negative, NaN or infinite.
    #[error("weight of marker {index} is {value}; weights must be finite and >= 0")]
    BadWeight {
        /// Marker index.
        index: usize,
        /// The value.
        value: f64,
    },
    /// A joint target names a joint that does not exist, or is not finite.
    #[error("joint target {index}: {message}")]
    BadTarget {
        /// Target index.
        index: usize,
        /// What is wrong.
        message: String,
    },
    /// The warm-start pose does not fit the skeleton.
    #[error("start pose: {0}")]
    BadStart(String),
    /// No marker (and no target) to fit.
    #[error("no marker present in the frame (all None or weight 0) and no joint target: nothing to fit")]
    NoMarkers,
    /// Too few markers for a cold start.
    #[error("cannot place the skeleton from {present} markers without a start pose: at least 3 non-collinear markers are needed (pass the previous pose as `start`)")]
    CannotInitialise {
        /// Markers present.
        present: usize,
    },
    /// Invalid options.
    #[error("invalid IK options: {0}")]
    BadOptions(String),
    /// A frame of a sequence failed.
    #[error("frame {frame}: {error}")]
    InFrame {
        /// Frame index.
        frame: usize,
        /// What went wrong in it.
        error: Box<IkError>,
    },
}

/// A point that must stay at or above the floor: `offset_m` in joint `joint`'s segment frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FloorPoint {
    /// Joint whose segment carries it.
    pub joint: usize,
    /// Position in that segment's frame, m.
    pub offset_m: Vector3<f64>,
}

/// IK options.
#[derive(Debug, Clone, PartialEq)]
pub struct IkOptions {
    /// Largest number of LM iterations (accepted steps).
    pub max_iterations: usize,
    /// Converged when the step moves no point by more than this, m, or the cost falls by less than a
    /// millionth of itself.
    pub tolerance_m: f64,
    /// Keep hinge angles in range and ball rotations under their largest angle.
    pub respect_limits: bool,
    /// Height of the floor, m: with `Some`, every end effector (joint without children) and every
    /// [`IkOptions::floor_points`] entry stays at or above it.
    pub floor_z_m: Option<f64>,
    /// Weight of the floor penalty, relative to a marker's 1.0.
    pub floor_weight: f64,
    /// Extra points kept above the floor besides the end effectors (a foot's sole under the heel and
    /// the ball, say).
    pub floor_points: Vec<FloorPoint>,
    /// Weight of the pull of every ball joint towards its rest rotation, m^2 per rad^2 (see the module
    /// documentation: resolves the directions the markers cannot see).
    pub rest_prior_weight: f64,
    /// Weight of the pull of every ball and hinge joint towards its rotation in the warm start, m^2 per
    /// rad^2 (only with a start pose). Keeps a joint whose markers are all missing where it was instead
    /// of letting the rest prior swing it back towards the T-pose; against a joint the markers see it is
    /// negligible (a marker 0.3 m away weighs ~0.1 m^2 per rad^2).
    pub start_prior_weight: f64,
    /// Starting Marquardt damping (relative to the diagonal of the normal equations).
    pub initial_damping: f64,
}

impl Default for IkOptions {
    fn default() -> Self {
        IkOptions {
            max_iterations: 50,
            tolerance_m: 1e-6,
            respect_limits: true,
            floor_z_m: None,
            floor_weight: 1e4,
            floor_points: Vec::new(),
            rest_prior_weight: 1e-7,
            start_prior_weight: 1e-6,
            initial_damping: 1e-4,
        }
    }
}

/// A joint pinned to a world position (foot locking, hand targets), with a weight relative to markers (1.0).
#[derive(Debug, Clone, PartialEq)]
pub struct JointTarget {
    /// Joint index.
    pub joint: usize,
    /// Where it should be, world, m.
    pub position_m: Point3<f64>,
    /// Weight relative to a marker's 1.0.
    pub weight: f64,
}

/// The result of one solve.
#[derive(Debug, Clone, PartialEq)]
pub struct IkResult {
    /// The fitted pose.
    pub pose: SkeletonPose,
    /// RMS distance of the present markers from the fitted ones, m.
    pub rms_m: f64,
    /// Per subject marker, its distance from the fitted marker, m (`None`: missing).
    pub residuals_m: Vec<Option<f64>>,
    /// LM iterations (accepted steps) taken.
    pub iterations: usize,
    /// Whether the step fell under the tolerance before `max_iterations`.
    pub converged: bool,
}

/// A joint's degrees of freedom, copied from the subject.
#[derive(Debug, Clone, Copy, PartialEq)]
enum Dof {
    Root,
    Ball { max: f64 },
    Hinge { axis: Vector3<f64>, min: f64, max: f64 },
    Fixed,
}

impl Dof {
    fn count(&self) -> usize {
        match self {
            Dof::Root => 6,
            Dof::Ball { .. } => 3,
            Dof::Hinge { .. } => 1,
            Dof::Fixed => 0,
        }
    }
}

#[derive(Debug, Clone)]
struct JointInfo {
    parent: Option<usize>,
    offset: Vector3<f64>,
    dof: Dof,
    /// First parameter index.
    param: usize,
    /// Largest rest distance from this joint to a marker or end point of its subtree, m (turns a
    /// rotation step into a displacement for the convergence test).
    reach: f64,
}

/// The pose being iterated: root translation, rotations (world for the root, local otherwise), hinge angles.
#[derive(Debug, Clone)]
struct State {
    root: Vector3<f64>,
    rot: Vec<UnitQuaternion<f64>>,
    angle: Vec<f64>,
}

/// Per-frame IK solver for one subject, with its buffers preallocated.
#[derive(Debug, Clone)]
pub struct IkSolver {
    subject: Subject,
    options: IkOptions,
    joints: Vec<JointInfo>,
    n_params: usize,
    /// For joint j, `chain[chain_start[j]..chain_start[j + 1]]`: the joints with DOF from the root down to j.
    chain: Vec<usize>,
    chain_start: Vec<usize>,
    /// End effectors plus the options' floor points.
    floor_points: Vec<FloorPoint>,
    state: State,
    trial: State,
    world: Vec<Isometry3<f64>>,
    trial_world: Vec<Isometry3<f64>>,
    jtj: DMatrix<f64>,
    a: DMatrix<f64>,
    g: DVector<f64>,
    delta: DVector<f64>,
    frozen: Vec<bool>,
    cols: Vec<Vector3<f64>>,
    idx: Vec<usize>,
    weights: Vec<f64>,
    /// The warm start's rotations and hinge angles, when the start prior applies.
    start_rot: Vec<UnitQuaternion<f64>>,
    start_angle: Vec<f64>,
    use_start_prior: bool,
}

fn validate_subject(subject: &Subject) -> Result<(), IkError> {
    let sk = &subject.skeleton;
    if sk.joints.is_empty() {
        return Err(IkError::InvalidSubject("the skeleton has no joints".into()));
    }
    if !sk.is_valid() {
        return Err(IkError::InvalidSubject(
            "the joint tree is broken: joint 0 must be the only root and every parent must come before its child"
                .into(),
        ));
    }
    for (i, j) in sk.joints.iter().enumerate() {
        if !j.offset_m.iter().all(|v| v.is_finite()) {
            return Err(IkError::InvalidSubject(format!("joint {i} ({}) has a non-finite offset", j.name)));
        }
        match (&j.kind, i) {
            (JointKind::Root, 0) => {}
            (JointKind::Root, _) => {
                return Err(IkError::InvalidSubject(format!("joint {i} ({}) is a root but is not joint 0", j.name)))
            }
            (_, 0) => return Err(IkError::InvalidSubject(format!("joint 0 ({}) must be of kind Root", j.name))),
            (JointKind::Ball { max_angle_rad }, _) => {
                if !(max_angle_rad.is_finite() && *max_angle_rad >= 0.0) {
                    return Err(IkError::InvalidSubject(format!(
                        "joint {i} ({}): ball max angle {max_angle_rad} must be finite and >= 0",
                        j.name
                    )));
                }
            }
            (JointKind::Hinge { axis, min_rad, max_rad }, _) => {
                if !axis.iter().all(|v| v.is_finite()) || (axis.norm() - 1.0).abs() > 1e-6 {
                    return Err(IkError::InvalidSubject(format!(
                        "joint {i} ({}): hinge axis is not a unit vector",
                        j.name
                    )));
                }
                if !(min_rad.is_finite() && max_rad.is_finite() && min_rad <= max_rad) {
                    return Err(IkError::InvalidSubject(format!(
                        "joint {i} ({}): hinge range {min_rad}..{max_rad} must be finite with min <= max",
                        j.name
                    )));
                }
            }
            (JointKind::Fixed, _) => {}
        }
    }
    if subject.markers.is_empty() {
        return Err(IkError::InvalidSubject("the subject has no markers".into()));
    }
    for (m, mk) in subject.markers.iter().enumerate() {
        if mk.segment >= sk.joints.len() {
            return Err(IkError::InvalidSubject(format!(
                "marker {m} ({}) is on segment {}, but the skeleton has {} joints",
                mk.name,
                mk.segment,
                sk.joints.len()
            )));
        }
        if !mk.offset_m.iter().all(|v| v.is_finite()) {
            return Err(IkError::InvalidSubject(format!("marker {m} ({}) has a non-finite offset", mk.name)));
        }
    }
    Ok(())
}

fn dof_of(kind: &JointKind) -> Dof {
    match kind {
        JointKind::Root => Dof::Root,
        JointKind::Ball { max_angle_rad } => Dof::Ball { max: *max_angle_rad },
        JointKind::Hinge { axis, min_rad, max_rad } => {
            Dof::Hinge { axis: axis.into_inner(), min: *min_rad, max: *max_rad }
        }
        JointKind::Fixed => Dof::Fixed,
    }
}

/// Rest position of every joint with the root at the origin (every frame parallel to the world).
fn rest_positions(subject: &Subject) -> Vec<Vector3<f64>> {
    let mut out: Vec<Vector3<f64>> = Vec::with_capacity(subject.skeleton.len());
    for j in &subject.skeleton.joints {
        let p = j.parent.and_then(|p| out.get(p).copied()).map_or_else(Vector3::zeros, |pp| pp + j.offset_m);
        out.push(p);
    }
    out
}

/// Angle of the twist of `q` about the unit `axis`, in (-pi, pi].
fn twist_angle(q: &UnitQuaternion<f64>, axis: &Vector3<f64>) -> f64 {
    let q = q.quaternion();
    let mut a = 2.0 * q.imag().dot(axis).atan2(q.w);
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

/// A ball rotation no longer than `max` (its axis kept).
fn clamp_ball(q: &UnitQuaternion<f64>, max: f64) -> UnitQuaternion<f64> {
    let angle = q.angle();
    if angle <= max {
        return *q;
    }
    match q.axis() {
        Some(axis) => UnitQuaternion::from_axis_angle(&axis, max),
        None => *q,
    }
}

/// Inverse of the right Jacobian of SO(3) at rotation vector `phi`: `log(exp(phi) exp(d)) ~ phi + J d`.
fn right_jacobian_inv(phi: &Vector3<f64>) -> Matrix3<f64> {
    let theta = phi.norm();
    let k = phi.cross_matrix();
    let c = if theta < 1e-4 {
        1.0 / 12.0 + theta * theta / 720.0
    } else {
        // Near pi the coefficient grows without bound; limits keep rotations well under it, and the
        // prior is tiny, so cap the angle where it is evaluated.
        let t = theta.min(3.0);
        1.0 / (t * t) - (1.0 + t.cos()) / (2.0 * t * t.sin())
    };
    Matrix3::identity() + 0.5 * k + c * k * k
}

/// In-place Cholesky of the lower triangle of the `n x n` matrix `a` (the upper triangle is not read),
/// then the solve of `a x = b` into `b`. `false` when `a` is not positive definite.
fn cholesky_solve(a: &mut DMatrix<f64>, b: &mut DVector<f64>) -> bool {
    let n = b.len();
    for j in 0..n {
        let mut d = a[(j, j)];
        for k in 0..j {
            d -= a[(j, k)] * a[(j, k)];
        }
        if !(d > 0.0 && d.is_finite()) {
            return false;
        }
        let d = d.sqrt();
        a[(j, j)] = d;
        for i in (j + 1)..n {
            let mut s = a[(i, j)];
            for k in 0..j {
                s -= a[(i, k)] * a[(j, k)];
            }
            a[(i, j)] = s / d;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[(i, k)] * b[k];
        }
        b[i] = s / a[(i, i)];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in (i + 1)..n {
            s -= a[(k, i)] * b[k];
        }
        b[i] = s / a[(i, i)];
    }
    true
}

impl IkSolver {
    /// A solver for `subject`; refuses an invalid skeleton or marker set, and invalid options.
    pub fn new(subject: &Subject, options: IkOptions) -> Result<IkSolver, IkError> {
        validate_subject(subject)?;
        let n = subject.skeleton.len();
        let mut joints = Vec::with_capacity(n);
        let mut n_params = 0;
        for j in &subject.skeleton.joints {
            let dof = dof_of(&j.kind);
            joints.push(JointInfo { parent: j.parent, offset: j.offset_m, dof, param: n_params, reach: 0.0 });
            n_params += dof.count();
        }
        // Chains of DOF joints from the root down to each joint.
        let mut chain = Vec::new();
        let mut chain_start = Vec::with_capacity(n + 1);
        for j in 0..n {
            chain_start.push(chain.len());
            let mut anc = Vec::new();
            let mut k = Some(j);
            while let Some(kk) = k {
                if joints[kk].dof.count() > 0 {
                    anc.push(kk);
                }
                k = joints[kk].parent;
            }
            anc.reverse();
            chain.extend(anc);
        }
        chain_start.push(chain.len());
        // End effectors: joints with no children.
        let mut has_child = vec![false; n];
        for j in &joints {
            if let Some(p) = j.parent {
                has_child[p] = true;
            }
        }
        let mut floor_points: Vec<FloorPoint> =
            (0..n).filter(|&j| !has_child[j]).map(|joint| FloorPoint { joint, offset_m: Vector3::zeros() }).collect();
        let mut solver_options = options;
        Self::check_options(&solver_options, n)?;
        floor_points.extend(solver_options.floor_points.iter().cloned());
        solver_options.floor_points.clear();
        // Reach: the largest rest distance from each joint to a marker or joint below it.
        let rest = rest_positions(subject);
        let mut points: Vec<(usize, Vector3<f64>)> =
            subject.markers.iter().map(|m| (m.segment, rest[m.segment] + m.offset_m)).collect();
        points.extend((0..n).map(|j| (j, rest[j])));
        points.extend(floor_points.iter().map(|f| (f.joint, rest[f.joint] + f.offset_m)));
        for (seg, p) in &points {
            let mut k = Some(*seg);
            while let Some(kk) = k {
                let d = (p - rest[kk]).norm();
                if d > joints[kk].reach {
                    joints[kk].reach = d;
                }
                k = joints[kk].parent;
            }
        }
        let max_chain = (0..n).map(|j| chain_start[j + 1] - chain_start[j]).max().unwrap_or(0) * 3 + 3;
        let state = State { root: Vector3::zeros(), rot: vec![UnitQuaternion::identity(); n], angle: vec![0.0; n] };
        Ok(IkSolver {
            subject: subject.clone(),
            options: solver_options,
            joints,
            n_params,
            chain,
            chain_start,
            floor_points,
            trial: state.clone(),
            state,
            world: vec![Isometry3::identity(); n],
            trial_world: vec![Isometry3::identity(); n],
            jtj: DMatrix::zeros(n_params, n_params),
            a: DMatrix::zeros(n_params, n_params),
            g: DVector::zeros(n_params),
            delta: DVector::zeros(n_params),
            frozen: vec![false; n_params],
            cols: vec![Vector3::zeros(); max_chain],
            idx: vec![0; max_chain],
            weights: vec![1.0; subject.markers.len()],
            start_rot: vec![UnitQuaternion::identity(); n],
            start_angle: vec![0.0; n],
            use_start_prior: false,
        })
    }

    fn check_options(o: &IkOptions, n: usize) -> Result<(), IkError> {
        if !(o.tolerance_m.is_finite() && o.tolerance_m >= 0.0) {
            return Err(IkError::BadOptions(format!("tolerance_m {} must be finite and >= 0", o.tolerance_m)));
        }
        if o.floor_z_m.is_some_and(|z| !z.is_finite()) {
            return Err(IkError::BadOptions("floor_z_m must be finite".into()));
        }
        for (name, w) in [
            ("floor_weight", o.floor_weight),
            ("rest_prior_weight", o.rest_prior_weight),
            ("start_prior_weight", o.start_prior_weight),
            ("initial_damping", o.initial_damping),
        ] {
            if !(w.is_finite() && w >= 0.0) {
                return Err(IkError::BadOptions(format!("{name} {w} must be finite and >= 0")));
            }
        }
        for f in &o.floor_points {
            if f.joint >= n || !f.offset_m.iter().all(|v| v.is_finite()) {
                return Err(IkError::BadOptions(format!(
                    "floor point on joint {} (the skeleton has {n}) must name a joint and be finite",
                    f.joint
                )));
            }
        }
        Ok(())
    }

    /// The subject it solves.
    pub fn subject(&self) -> &Subject {
        &self.subject
    }

    /// The options (the floor points listed are the extra ones only).
    pub fn options(&self) -> &IkOptions {
        &self.options
    }

    /// Number of parameters of the LM (6 for the root, 3 per ball joint, 1 per hinge).
    pub fn parameter_count(&self) -> usize {
        self.n_params
    }

    /// Change the height of the floor (`None`: no floor).
    pub fn set_floor(&mut self, floor_z_m: Option<f64>) {
        self.options.floor_z_m = floor_z_m.filter(|z| z.is_finite());
    }

    /// Fit one frame. `observed[m]` is subject marker m, world metres; `weights` per marker (None: the
    /// subject's 1.0s); `start`: warm start (None: initial pose from [`initial_pose`]).
    pub fn solve(
        &mut self,
        observed: &[Option<Point3<f64>>],
        weights: Option<&[f64]>,
        start: Option<&SkeletonPose>,
        targets: &[JointTarget],
    ) -> Result<IkResult, IkError> {
        let nm = self.subject.markers.len();
        let nj = self.joints.len();
        if observed.len() != nm {
            return Err(IkError::WrongCount { what: "observed markers", expected: nm, got: observed.len() });
        }
        for (index, o) in observed.iter().enumerate() {
            if o.is_some_and(|p| !p.coords.iter().all(|v| v.is_finite())) {
                return Err(IkError::NonFiniteMarker { index, name: self.subject.markers[index].name.clone() });
            }
        }
        match weights {
            Some(w) => {
                if w.len() != nm {
                    return Err(IkError::WrongCount { what: "marker weights", expected: nm, got: w.len() });
                }
                for (index, &value) in w.iter().enumerate() {
                    if !(value.is_finite() && value >= 0.0) {
                        return Err(IkError::BadWeight { index, value });
                    }
                }
                self.weights.copy_from_slice(w);
            }
            None => self.weights.iter_mut().for_each(|w| *w = 1.0),
        }
        for (index, t) in targets.iter().enumerate() {
            if t.joint >= nj {
                return Err(IkError::BadTarget {
                    index,
                    message: format!("joint {} does not exist ({nj} joints)", t.joint),
                });
            }
            if !(t.position_m.coords.iter().all(|v| v.is_finite()) && t.weight.is_finite() && t.weight >= 0.0) {
                return Err(IkError::BadTarget {
                    index,
                    message: "position and weight must be finite, the weight >= 0".into(),
                });
            }
        }
        let present = observed.iter().zip(&self.weights).filter(|(o, w)| o.is_some() && **w > 0.0).count();
        if present == 0 && targets.iter().all(|t| t.weight <= 0.0) {
            return Err(IkError::NoMarkers);
        }
        let start_pose = match start {
            Some(s) => {
                if s.rotations.len() != nj {
                    return Err(IkError::BadStart(format!("{} rotations for {nj} joints", s.rotations.len())));
                }
                if !s.root_position_m.iter().all(|v| v.is_finite())
                    || !s.rotations.iter().all(|q| q.coords.iter().all(|v| v.is_finite()))
                {
                    return Err(IkError::BadStart("not finite".into()));
                }
                s.clone()
            }
            None => initial_pose(&self.subject, observed).ok_or(IkError::CannotInitialise { present })?,
        };
        self.load_state(&start_pose);
        self.use_start_prior = start.is_some() && self.options.start_prior_weight > 0.0;
        if self.use_start_prior {
            self.start_rot.copy_from_slice(&self.state.rot);
            self.start_angle.copy_from_slice(&self.state.angle);
        }
        Ok(self.iterate(observed, targets))
    }

    fn load_state(&mut self, pose: &SkeletonPose) {
        self.state.root = pose.root_position_m;
        for (k, j) in self.joints.iter().enumerate() {
            let q = UnitQuaternion::new_normalize(*pose.rotations[k].quaternion());
            let q = if q.quaternion().norm().is_finite() { q } else { UnitQuaternion::identity() };
            match j.dof {
                Dof::Root => self.state.rot[k] = q,
                Dof::Ball { max } => {
                    self.state.rot[k] = if self.options.respect_limits { clamp_ball(&q, max) } else { q };
                }
                Dof::Hinge { axis, min, max } => {
                    let mut a = twist_angle(&q, &axis);
                    if self.options.respect_limits {
                        a = a.clamp(min, max);
                    }
                    self.state.angle[k] = a;
                    self.state.rot[k] = UnitQuaternion::from_scaled_axis(axis * a);
                }
                Dof::Fixed => self.state.rot[k] = UnitQuaternion::identity(),
            }
        }
    }

    fn forward(joints: &[JointInfo], s: &State, world: &mut [Isometry3<f64>]) {
        for (k, j) in joints.iter().enumerate() {
            world[k] = match j.parent {
                None => Isometry3::from_parts(Translation3::from(s.root), s.rot[k]),
                Some(p) => world[p] * Isometry3::from_parts(Translation3::from(j.offset), s.rot[k]),
            };
        }
    }

    /// Total cost of the state whose forward kinematics is `world`.
    fn cost(
        &self,
        s: &State,
        world: &[Isometry3<f64>],
        observed: &[Option<Point3<f64>>],
        targets: &[JointTarget],
    ) -> f64 {
        let mut c = 0.0;
        for (m, mk) in self.subject.markers.iter().enumerate() {
            if let Some(o) = observed[m] {
                let w = self.weights[m];
                if w > 0.0 {
                    c += w * (world[mk.segment] * Point3::from(mk.offset_m) - o).norm_squared();
                }
            }
        }
        for t in targets {
            c += t.weight * (Point3::from(world[t.joint].translation.vector) - t.position_m).norm_squared();
        }
        if let Some(floor) = self.options.floor_z_m {
            for f in &self.floor_points {
                let z = (world[f.joint] * Point3::from(f.offset_m)).z;
                if z < floor {
                    c += self.options.floor_weight * (z - floor).powi(2);
                }
            }
        }
        if self.options.rest_prior_weight > 0.0 {
            for (k, j) in self.joints.iter().enumerate() {
                if let Dof::Ball { .. } = j.dof {
                    c += self.options.rest_prior_weight * s.rot[k].scaled_axis().norm_squared();
                }
            }
        }
        if self.use_start_prior {
            let ws = self.options.start_prior_weight;
            for (k, j) in self.joints.iter().enumerate() {
                match j.dof {
                    Dof::Ball { .. } => c += ws * (self.start_rot[k].inverse() * s.rot[k]).scaled_axis().norm_squared(),
                    Dof::Hinge { .. } => c += ws * (s.angle[k] - self.start_angle[k]).powi(2),
                    Dof::Root | Dof::Fixed => {}
                }
            }
        }
        c
    }

    /// The Jacobian columns of a point `x` carried by segment `seg` (into `cols`, `idx`); returns their count.
    fn columns(&mut self, seg: usize, x: &Point3<f64>) -> usize {
        let mut n = 0;
        for c in self.chain_start[seg]..self.chain_start[seg + 1] {
            let k = self.chain[c];
            let j = &self.joints[k];
            let w = &self.world[k];
            let arm = x - Point3::from(w.translation.vector);
            match j.dof {
                Dof::Root => {
                    for i in 0..3 {
                        self.cols[n] = Vector3::ith(i, 1.0);
                        self.idx[n] = j.param + i;
                        n += 1;
                    }
                    for i in 0..3 {
                        self.cols[n] = (w.rotation * Vector3::ith(i, 1.0)).cross(&arm);
                        self.idx[n] = j.param + 3 + i;
                        n += 1;
                    }
                }
                Dof::Ball { .. } => {
                    for i in 0..3 {
                        self.cols[n] = (w.rotation * Vector3::ith(i, 1.0)).cross(&arm);
                        self.idx[n] = j.param + i;
                        n += 1;
                    }
                }
                Dof::Hinge { axis, .. } => {
                    self.cols[n] = (w.rotation * axis).cross(&arm);
                    self.idx[n] = j.param;
                    n += 1;
                }
                Dof::Fixed => {}
            }
        }
        n
    }

    /// Add `w * J^T J` and `w * J^T r` of a 3-vector residual `r` (columns in `cols`).
    fn accumulate(&mut self, n: usize, w: f64, r: &Vector3<f64>) {
        for a in 0..n {
            let ca = self.cols[a];
            let ia = self.idx[a];
            self.g[ia] += w * ca.dot(r);
            for b in 0..=a {
                self.jtj[(ia, self.idx[b])] += w * ca.dot(&self.cols[b]);
            }
        }
    }

    /// The normal equations at the current state (lower triangle of `jtj`, gradient `g`).
    fn build(&mut self, observed: &[Option<Point3<f64>>], targets: &[JointTarget]) {
        self.jtj.fill(0.0);
        self.g.fill(0.0);
        for (m, obs) in observed.iter().enumerate() {
            let Some(o) = *obs else { continue };
            let w = self.weights[m];
            if w <= 0.0 {
                continue;
            }
            let seg = self.subject.markers[m].segment;
            let x = self.world[seg] * Point3::from(self.subject.markers[m].offset_m);
            let n = self.columns(seg, &x);
            self.accumulate(n, w, &(x - o));
        }
        for t in targets {
            if t.weight <= 0.0 {
                continue;
            }
            let x = Point3::from(self.world[t.joint].translation.vector);
            let n = self.columns(t.joint, &x);
            self.accumulate(n, t.weight, &(x - t.position_m));
        }
        if let Some(floor) = self.options.floor_z_m {
            let wf = self.options.floor_weight;
            for f in 0..self.floor_points.len() {
                let (joint, off) = (self.floor_points[f].joint, self.floor_points[f].offset_m);
                let x = self.world[joint] * Point3::from(off);
                if x.z >= floor {
                    continue;
                }
                let n = self.columns(joint, &x);
                // Only the z row: keep the z components.
                for c in &mut self.cols[..n] {
                    *c = Vector3::new(0.0, 0.0, c.z);
                }
                self.accumulate(n, wf, &Vector3::new(0.0, 0.0, x.z - floor));
            }
        }
        let wp = self.options.rest_prior_weight;
        let ws = if self.use_start_prior { self.options.start_prior_weight } else { 0.0 };
        for k in 0..self.joints.len() {
            let p = self.joints[k].param;
            match self.joints[k].dof {
                Dof::Ball { .. } => {
                    for (w, phi) in [
                        (wp, self.state.rot[k].scaled_axis()),
                        (ws, (self.start_rot[k].inverse() * self.state.rot[k]).scaled_axis()),
                    ] {
                        if w <= 0.0 {
                            continue;
                        }
                        // log(q0^-1 q exp(d)) ~ phi + Jr^-1(phi) d.
                        let jr = right_jacobian_inv(&phi);
                        let grad = jr.transpose() * phi * w;
                        let h = jr.transpose() * jr * w;
                        for a in 0..3 {
                            self.g[p + a] += grad[a];
                            for b in 0..=a {
                                self.jtj[(p + a, p + b)] += h[(a, b)];
                            }
                        }
                    }
                }
                Dof::Hinge { .. } if ws > 0.0 => {
                    self.g[p] += ws * (self.state.angle[k] - self.start_angle[k]);
                    self.jtj[(p, p)] += ws;
                }
                _ => {}
            }
        }
    }

    /// Apply `delta` to the current state into the trial state, projected onto the limits.
    fn step_trial(&mut self) {
        self.trial.root = self.state.root;
        for (k, j) in self.joints.iter().enumerate() {
            let p = j.param;
            let d = &self.delta;
            match j.dof {
                Dof::Root => {
                    self.trial.root = self.state.root + Vector3::new(d[p], d[p + 1], d[p + 2]);
                    self.trial.rot[k] = self.state.rot[k]
                        * UnitQuaternion::from_scaled_axis(Vector3::new(d[p + 3], d[p + 4], d[p + 5]));
                }
                Dof::Ball { max } => {
                    let q =
                        self.state.rot[k] * UnitQuaternion::from_scaled_axis(Vector3::new(d[p], d[p + 1], d[p + 2]));
                    self.trial.rot[k] = if self.options.respect_limits { clamp_ball(&q, max) } else { q };
                }
                Dof::Hinge { axis, min, max } => {
                    let mut a = self.state.angle[k] + d[p];
                    if self.options.respect_limits {
                        a = a.clamp(min, max);
                    }
                    self.trial.angle[k] = a;
                    self.trial.rot[k] = UnitQuaternion::from_scaled_axis(axis * a);
                }
                Dof::Fixed => self.trial.rot[k] = UnitQuaternion::identity(),
            }
        }
    }

    /// Largest displacement of any point the step `delta` could cause, m (rotation x reach).
    fn step_size(&self) -> f64 {
        let d = &self.delta;
        let mut s: f64 = 0.0;
        for j in &self.joints {
            let p = j.param;
            let m = match j.dof {
                Dof::Root => {
                    Vector3::new(d[p], d[p + 1], d[p + 2]).norm()
                        + Vector3::new(d[p + 3], d[p + 4], d[p + 5]).norm() * j.reach
                }
                Dof::Ball { .. } => Vector3::new(d[p], d[p + 1], d[p + 2]).norm() * j.reach,
                Dof::Hinge { .. } => d[p].abs() * j.reach,
                Dof::Fixed => 0.0,
            };
            s = s.max(m);
        }
        s
    }

    fn iterate(&mut self, observed: &[Option<Point3<f64>>], targets: &[JointTarget]) -> IkResult {
        let np = self.n_params;
        Self::forward(&self.joints, &self.state, &mut self.world);
        let mut cost = self.cost(&self.state, &self.world, observed, targets);
        let mut lambda = self.options.initial_damping.max(1e-12);
        let mut iterations = 0;
        let mut converged = false;
        while iterations < self.options.max_iterations {
            self.build(observed, targets);
            // Active set: hinges on a bound whose descent direction leaves the range.
            self.frozen.iter_mut().for_each(|f| *f = false);
            if self.options.respect_limits {
                for (k, j) in self.joints.iter().enumerate() {
                    if let Dof::Hinge { min, max, .. } = j.dof {
                        let a = self.state.angle[k];
                        let descent = -self.g[j.param];
                        if (a <= min && descent < 0.0) || (a >= max && descent > 0.0) {
                            self.frozen[j.param] = true;
                        }
                    }
                }
            }
            let mut accepted = false;
            let mut stop = false;
            for _ in 0..12 {
                for c in 0..np {
                    for r in c..np {
                        self.a[(r, c)] = self.jtj[(r, c)];
                    }
                }
                for i in 0..np {
                    let d = self.jtj[(i, i)].max(1e-9);
                    self.a[(i, i)] += lambda * d + 1e-12;
                    self.delta[i] = -self.g[i];
                }
                for i in 0..np {
                    if self.frozen[i] {
                        for c in 0..np {
                            if c <= i {
                                self.a[(i, c)] = 0.0;
                            } else {
                                self.a[(c, i)] = 0.0;
                            }
                        }
                        self.a[(i, i)] = 1.0;
                        self.delta[i] = 0.0;
                    }
                }
                if !cholesky_solve(&mut self.a, &mut self.delta) {
                    lambda *= 10.0;
                    continue;
                }
                self.step_trial();
                Self::forward(&self.joints, &self.trial, &mut self.trial_world);
                let trial_cost = self.cost(&self.trial, &self.trial_world, observed, targets);
                let small = self.step_size() <= self.options.tolerance_m;
                if trial_cost <= cost {
                    std::mem::swap(&mut self.state, &mut self.trial);
                    std::mem::swap(&mut self.world, &mut self.trial_world);
                    let gain = cost - trial_cost;
                    cost = trial_cost;
                    lambda = (lambda * 0.1).max(1e-12);
                    accepted = true;
                    // Converged: no point moves by more than the tolerance, or the cost fell by less than
                    // a millionth (with noisy markers the step then only wanders along directions the
                    // markers barely see, changing the fit by nothing measurable).
                    if small || gain <= RELATIVE_GAIN * cost {
                        converged = true;
                    }
                    break;
                }
                if small {
                    // Even a tiny step raises the cost: at the minimum to round-off.
                    converged = true;
                    stop = true;
                    break;
                }
                lambda *= 10.0;
                if lambda > 1e12 {
                    stop = true;
                    break;
                }
            }
            if accepted {
                iterations += 1;
            }
            if converged || stop || !accepted {
                break;
            }
        }
        // Exact floor: lift the whole body by whatever violation the penalty left (micrometres).
        if let Some(floor) = self.options.floor_z_m {
            let low = self
                .floor_points
                .iter()
                .map(|f| (self.world[f.joint] * Point3::from(f.offset_m)).z)
                .fold(f64::INFINITY, f64::min);
            if low < floor {
                // (1e-12 m more, so rounding in the forward kinematics cannot leave it 1e-16 under.)
                self.state.root.z += floor - low + 1e-12;
                Self::forward(&self.joints, &self.state, &mut self.world);
            }
        }
        let mut sum = 0.0;
        let mut count = 0usize;
        let residuals_m: Vec<Option<f64>> = self
            .subject
            .markers
            .iter()
            .zip(observed)
            .map(|(mk, o)| {
                o.map(|o| {
                    let d = (self.world[mk.segment] * Point3::from(mk.offset_m) - o).norm();
                    sum += d * d;
                    count += 1;
                    d
                })
            })
            .collect();
        let rms_m = if count > 0 { (sum / count as f64).sqrt() } else { 0.0 };
        IkResult {
            pose: SkeletonPose { root_position_m: self.state.root, rotations: self.state.rot.clone() },
            rms_m,
            residuals_m,
            iterations,
            converged,
        }
    }
}

/// Rotation `r` minimising `sum w |r a_i - b_i|^2` (no translation; Kabsch by SVD with the reflection
/// fixed). `None` when the points do not span two directions.
fn kabsch(pairs: &[(Vector3<f64>, Vector3<f64>, f64)]) -> Option<UnitQuaternion<f64>> {
    let mut h = Matrix3::zeros();
    for (a, b, w) in pairs {
        h += *w * b * a.transpose();
    }
    let svd = h.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let s = svd.singular_values;
    // Sort is not guaranteed: check the two largest.
    let mut sv = [s[0], s[1], s[2]];
    sv.sort_by(|a, b| b.total_cmp(a));
    if sv[0].is_nan() || sv[0] <= 0.0 || sv[1] <= 1e-9 * sv[0] {
        return None;
    }
    let d = (u * vt).determinant().signum();
    let mut dm = Matrix3::identity();
    // Flip the axis of the smallest singular value.
    let smallest = (0..3).min_by(|&i, &j| svd.singular_values[i].total_cmp(&svd.singular_values[j])).unwrap_or(2);
    dm[(smallest, smallest)] = d;
    let r = u * dm * vt;
    Some(UnitQuaternion::from_matrix(&r))
}

/// The rotation of the subject joint `j`'s kind nearest to `q` (hinge: its twist about the axis).
fn project_kind(kind: &JointKind, q: &UnitQuaternion<f64>) -> UnitQuaternion<f64> {
    match kind {
        JointKind::Root => *q,
        JointKind::Ball { max_angle_rad } => clamp_ball(q, *max_angle_rad),
        JointKind::Hinge { axis, min_rad, max_rad } => {
            let a = twist_angle(q, axis).clamp(*min_rad, *max_rad);
            UnitQuaternion::from_axis_angle(axis, a)
        }
        JointKind::Fixed => UnitQuaternion::identity(),
    }
}

/// The initial pose for a cold start (see the module documentation): root by Kabsch of its markers,
/// every other segment rotated about its joint centre by Kabsch of its markers. `None` when fewer than
/// three non-collinear markers are present, or the subject is invalid.
pub fn initial_pose(subject: &Subject, observed: &[Option<Point3<f64>>]) -> Option<SkeletonPose> {
    validate_subject(subject).ok()?;
    if observed.len() != subject.markers.len() {
        return None;
    }
    let finite = |p: &Point3<f64>| p.coords.iter().all(|v| v.is_finite());
    let sk = &subject.skeleton;
    let n = sk.len();
    let rest = rest_positions(subject);
    let present: Vec<(usize, Point3<f64>)> =
        observed.iter().enumerate().filter_map(|(m, o)| o.filter(finite).map(|p| (m, p))).collect();
    if present.len() < 3 {
        return None;
    }
    let rest_marker = |m: usize| rest[subject.markers[m].segment] + subject.markers[m].offset_m;
    // Markers present per segment.
    let mut own: Vec<Vec<(usize, Point3<f64>)>> = vec![Vec::new(); n];
    for &(m, p) in &present {
        own[subject.markers[m].segment].push((m, p));
    }
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); n];
    for (i, j) in sk.joints.iter().enumerate() {
        if let Some(p) = j.parent {
            children[p].push(i);
        }
    }
    // Markers of the nearest descendants that have some (breadth-first, first level with markers).
    let nearest_descendants = |j: usize| -> Vec<(usize, Point3<f64>)> {
        let mut level = children[j].clone();
        while !level.is_empty() {
            let found: Vec<(usize, Point3<f64>)> = level.iter().flat_map(|&c| own[c].iter().copied()).collect();
            if !found.is_empty() {
                return found;
            }
            level = level.iter().flat_map(|&c| children[c].iter().copied()).collect();
        }
        Vec::new()
    };

    let mut world: Vec<Isometry3<f64>> = Vec::with_capacity(n);
    let mut rotations = Vec::with_capacity(n);
    let mut root_position = Vector3::zeros();
    for (j, joint) in sk.joints.iter().enumerate() {
        match joint.parent {
            None => {
                // Free Kabsch (with translation) of the root's markers, or of every marker in the rest pose.
                let pts: Vec<(Vector3<f64>, Vector3<f64>)> = if own[j].len() >= 3 {
                    own[j].iter().map(|&(m, p)| (rest_marker(m) - rest[j], p.coords)).collect()
                } else {
                    present.iter().map(|&(m, p)| (rest_marker(m) - rest[j], p.coords)).collect()
                };
                let k = pts.len() as f64;
                let ca = pts.iter().fold(Vector3::zeros(), |s, (a, _)| s + a) / k;
                let cb = pts.iter().fold(Vector3::zeros(), |s, (_, b)| s + b) / k;
                let pairs: Vec<_> = pts.iter().map(|(a, b)| (a - ca, b - cb, 1.0)).collect();
                let q = kabsch(&pairs)?;
                root_position = cb - q * ca;
                rotations.push(q);
                world.push(Isometry3::from_parts(Translation3::from(root_position), q));
            }
            Some(parent) => {
                let pw = world[parent];
                let pivot = pw * Point3::from(joint.offset_m);
                let mut pts: Vec<(Vector3<f64>, Vector3<f64>)> =
                    own[j].iter().map(|&(m, p)| (rest_marker(m) - rest[j], p - pivot)).collect();
                if pts.is_empty() {
                    pts = nearest_descendants(j).iter().map(|&(m, p)| (rest_marker(m) - rest[j], p - pivot)).collect();
                }
                // World rotation of the segment: Kabsch about the pivot, or the smallest turn from the
                // parent-continued orientation towards one marker, or the parent's orientation.
                let base = pw.rotation;
                let pairs: Vec<_> = pts.iter().map(|(a, b)| (*a, *b, 1.0)).collect();
                let rw = if pts.len() >= 2 { kabsch(&pairs) } else { None }
                    .or_else(|| {
                        let (a, b) = pts.iter().find(|(a, b)| a.norm() > 1e-6 && b.norm() > 1e-6)?;
                        let turn = UnitQuaternion::rotation_between(&(base * a), b)?;
                        Some(turn * base)
                    })
                    .unwrap_or(base);
                let local = project_kind(&joint.kind, &(base.inverse() * rw));
                rotations.push(local);
                world.push(pw * Isometry3::from_parts(Translation3::from(joint.offset_m), local));
            }
        }
    }
    Some(SkeletonPose { root_position_m: root_position, rotations })
}

/// The rotation error between two poses' joint `j` local rotations, rad (the angle of `a^-1 b`).
pub fn local_rotation_error(a: &SkeletonPose, b: &SkeletonPose, j: usize) -> Option<f64> {
    Some(a.rotations.get(j)?.angle_to(b.rotations.get(j)?))
}

/// Hinge axis helper: the unit vector `v` (or `None` if zero).
pub fn unit_axis(v: Vector3<f64>) -> Option<Unit<Vector3<f64>>> {
    Unit::try_new(v, 1e-12)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::skeleton::model::{MarkerAttachment, Skeleton, SkeletonJoint};
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};

    /// A small body: pelvis (root), spine, one leg (hip ball, knee hinge, ankle ball, toe fixed),
    /// three markers on each segment with markers.
    fn subject() -> Subject {
        let j = |name: &str, parent: Option<usize>, offset: [f64; 3], kind: JointKind| SkeletonJoint {
            name: name.into(),
            parent,
            offset_m: Vector3::from(offset),
            kind,
        };
        let ball = JointKind::Ball { max_angle_rad: 2.5 };
        let skeleton = Skeleton {
            joints: vec![
                j("pelvis", None, [0.0; 3], JointKind::Root),
                j("spine", Some(0), [0.0, 0.0, 0.1], ball.clone()),
                j("hip", Some(0), [0.0, 0.1, -0.05], ball.clone()),
                j(
                    "knee",
                    Some(2),
                    [0.0, 0.0, -0.43],
                    JointKind::Hinge { axis: Vector3::y_axis(), min_rad: 0.0, max_rad: 2.6 },
                ),
                j("ankle", Some(3), [0.0, 0.0, -0.42], ball),
                j("toe", Some(4), [0.15, 0.0, -0.04], JointKind::Fixed),
            ],
        };
        let m = |name: &str, segment: usize, o: [f64; 3]| MarkerAttachment {
            name: name.into(),
            segment,
            offset_m: Vector3::from(o),
        };
        Subject {
            skeleton,
            markers: vec![
                m("P1", 0, [0.1, 0.1, 0.0]),
                m("P2", 0, [0.1, -0.1, 0.0]),
                m("P3", 0, [-0.1, 0.0, 0.05]),
                m("S1", 1, [0.1, 0.0, 0.2]),
                m("S2", 1, [-0.1, 0.05, 0.25]),
                m("S3", 1, [0.0, -0.1, 0.3]),
                m("T1", 2, [0.0, 0.08, -0.2]),
                m("T2", 2, [0.07, 0.0, -0.3]),
                m("T3", 2, [0.0, 0.07, -0.43]),
                m("K1", 3, [0.0, 0.06, -0.2]),
                m("K2", 3, [0.05, 0.0, -0.3]),
                m("K3", 3, [0.0, 0.06, -0.42]),
                m("F1", 4, [-0.05, 0.0, -0.05]),
                m("F2", 4, [0.13, 0.03, -0.04]),
                m("F3", 4, [0.1, -0.04, -0.04]),
            ],
        }
    }

    fn pose(t: f64) -> SkeletonPose {
        let s = subject();
        let mut p = s.skeleton.rest_pose(Vector3::new(0.3 * t, 0.1, 0.95));
        let rot = |x: f64, y: f64, z: f64| UnitQuaternion::from_euler_angles(x, y, z);
        p.rotations[0] = rot(0.05 * t.sin(), 0.1, 0.3 * t);
        p.rotations[1] = rot(0.1, -0.05 * t.cos(), 0.2);
        p.rotations[2] = rot(0.1 * t.sin(), -0.5 * t.cos(), 0.1);
        p.rotations[3] = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.6 + 0.4 * t.sin());
        p.rotations[4] = rot(0.05, -0.2 * t.sin(), 0.05);
        p
    }

    fn observe(s: &Subject, p: &SkeletonPose) -> Vec<Option<Point3<f64>>> {
        s.marker_positions(p).into_iter().map(Some).collect()
    }

    fn joint_error(s: &Subject, a: &SkeletonPose, b: &SkeletonPose) -> f64 {
        let (pa, pb) = (s.skeleton.joint_positions(a), s.skeleton.joint_positions(b));
        pa.iter().zip(&pb).map(|(x, y)| (x - y).norm()).fold(0.0, f64::max)
    }

    /// Noise-free markers, cold start: every joint back to 1e-6 m (the rest prior's bias is ~1e-7 rad x
    /// 0.5 m; LM stops at a 1e-6 m step), rotations to 1e-5 rad.
    #[test]
    fn recovers_exact_pose_cold_and_warm() {
        let s = subject();
        let mut solver = IkSolver::new(&s, IkOptions::default()).unwrap();
        let mut prev: Option<SkeletonPose> = None;
        for k in 0..20 {
            let truth = pose(k as f64 * 0.3);
            let r = solver.solve(&observe(&s, &truth), None, prev.as_ref(), &[]).unwrap();
            assert!(r.converged, "frame {k}: {r:?}");
            assert!(joint_error(&s, &r.pose, &truth) < 1e-6, "frame {k}: {}", joint_error(&s, &r.pose, &truth));
            for j in 0..s.skeleton.len() {
                if matches!(s.skeleton.joints[j].kind, JointKind::Fixed) {
                    continue;
                }
                let e = local_rotation_error(&r.pose, &truth, j).unwrap();
                assert!(e < 1e-5, "frame {k} joint {j}: {e}");
            }
            assert!(r.rms_m < 1e-6);
            prev = Some(r.pose);
        }
    }

    /// The analytic Jacobian equals central differences of forward kinematics (1e-7: h = 1e-6, the
    /// truncation error is O(h^2) and round-off ~1e-10 / h).
    #[test]
    fn jacobian_matches_finite_differences() {
        let s = subject();
        let mut solver = IkSolver::new(&s, IkOptions::default()).unwrap();
        let truth = pose(0.7);
        solver.load_state(&truth);
        IkSolver::forward(&solver.joints, &solver.state, &mut solver.world);
        let np = solver.n_params;
        for (m, mk) in s.markers.clone().iter().enumerate() {
            let x = solver.world[mk.segment] * Point3::from(mk.offset_m);
            let n = solver.columns(mk.segment, &x);
            let mut analytic = vec![Vector3::zeros(); np];
            for c in 0..n {
                analytic[solver.idx[c]] = solver.cols[c];
            }
            for (p, an) in analytic.iter().enumerate() {
                let h = 1e-6;
                let mut eval = |sign: f64| {
                    solver.delta.fill(0.0);
                    solver.delta[p] = sign * h;
                    solver.step_trial();
                    IkSolver::forward(&solver.joints, &solver.trial, &mut solver.trial_world);
                    solver.trial_world[mk.segment] * Point3::from(mk.offset_m)
                };
                let numeric = (eval(1.0) - eval(-1.0)) / (2.0 * h);
                assert!((numeric - an).norm() < 1e-7, "marker {m} param {p}: {numeric} vs {an}");
            }
        }
    }

    /// Seeded noise of 1 mm: joints within 3 mm RMS (15 markers over 6 segments: per-joint error is
    /// about noise x sqrt(params / markers-ish) ~ 1-2 mm; 3 mm leaves room for the seed).
    #[test]
    fn noisy_markers_and_missing_ones() {
        let s = subject();
        let mut solver = IkSolver::new(&s, IkOptions::default()).unwrap();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let noise = Normal::new(0.0, 0.001).unwrap();
        let mut sum = 0.0;
        let mut count = 0.0;
        let mut prev: Option<SkeletonPose> = None;
        for k in 0..40 {
            let truth = pose(k as f64 * 0.1);
            let mut obs = observe(&s, &truth);
            for (i, o) in obs.iter_mut().enumerate() {
                if let Some(p) = o {
                    *p += Vector3::from_fn(|_, _| noise.sample(&mut rng));
                }
                // Drop one pelvis and one thigh marker on odd frames.
                if k % 2 == 1 && (i == 1 || i == 7) {
                    *o = None;
                }
            }
            let r = solver.solve(&obs, None, prev.as_ref(), &[]).unwrap();
            assert_eq!(r.residuals_m[1].is_none(), k % 2 == 1);
            let (pa, pb) = (s.skeleton.joint_positions(&r.pose), s.skeleton.joint_positions(&truth));
            for (x, y) in pa.iter().zip(&pb) {
                sum += (x - y).norm_squared();
                count += 1.0;
            }
            prev = Some(r.pose);
        }
        let rms = (sum / count).sqrt();
        assert!(rms < 0.003, "joint RMS {rms}");
    }

    /// A knee target that needs hyper-extension: the knee stays at its 0 bound, and without limits it
    /// goes past it (so the limit is what held it).
    #[test]
    fn hinge_limit_holds_against_a_target() {
        let s = subject();
        let mut truth = pose(0.0);
        truth.rotations[3] = UnitQuaternion::from_axis_angle(&Vector3::y_axis(), -0.4);
        let mut obs = observe(&s, &truth);
        // Markers of the leg only (the pelvis and spine too, to hold the root).
        for o in obs.iter_mut().skip(12) {
            *o = None;
        }
        let start = pose(0.0);
        let mut solver = IkSolver::new(&s, IkOptions::default()).unwrap();
        let r = solver.solve(&obs, None, Some(&start), &[]).unwrap();
        let knee = twist_angle(&r.pose.rotations[3], &Vector3::y());
        assert!((0.0..=1e-9).contains(&knee), "knee {knee}");
        let mut free = IkSolver::new(&s, IkOptions { respect_limits: false, ..IkOptions::default() }).unwrap();
        let r = free.solve(&obs, None, Some(&start), &[]).unwrap();
        let knee = twist_angle(&r.pose.rotations[3], &Vector3::y());
        // 1e-4 rad: the start prior (1e-6) pulls it towards the start's 0.6 rad by ~2e-5 rad.
        assert!((knee + 0.4).abs() < 1e-4, "unconstrained knee {knee}");
    }

    /// Markers 5 cm under the floor: the toe and the extra heel point end at or above z = 0 exactly.
    #[test]
    fn floor_keeps_end_effectors_up() {
        let s = subject();
        let truth = pose(0.0);
        let mut obs = observe(&s, &truth);
        let low = s.skeleton.joint_positions(&truth)[5].z;
        for p in obs.iter_mut().flatten() {
            p.z -= low + 0.05;
        }
        let heel = FloorPoint { joint: 4, offset_m: Vector3::new(-0.05, 0.0, -0.08) };
        let opts = IkOptions { floor_z_m: Some(0.0), floor_points: vec![heel.clone()], ..IkOptions::default() };
        let mut solver = IkSolver::new(&s, opts).unwrap();
        let r = solver.solve(&obs, None, None, &[]).unwrap();
        let w = s.skeleton.forward(&r.pose);
        assert!(w[5].translation.vector.z >= 0.0, "toe {}", w[5].translation.vector.z);
        assert!((w[4] * Point3::from(heel.offset_m)).z >= 0.0);
    }

    #[test]
    fn bad_input_is_refused() {
        let s = subject();
        let mut solver = IkSolver::new(&s, IkOptions::default()).unwrap();
        let mut obs = observe(&s, &pose(0.0));
        assert!(matches!(solver.solve(&obs[..3], None, None, &[]), Err(IkError::WrongCount { .. })));
        obs[2] = Some(Point3::new(f64::NAN, 0.0, 0.0));
        assert!(matches!(solver.solve(&obs, None, None, &[]), Err(IkError::NonFiniteMarker { index: 2, .. })));
        let none = vec![None; s.markers.len()];
        assert!(matches!(solver.solve(&none, None, None, &[]), Err(IkError::NoMarkers)));
        let mut two = none.clone();
        two[0] = Some(Point3::origin());
        two[1] = Some(Point3::new(0.1, 0.0, 0.0));
        assert!(matches!(solver.solve(&two, None, None, &[]), Err(IkError::CannotInitialise { present: 2 })));
        let obs = observe(&s, &pose(0.0));
        let w = vec![-1.0; s.markers.len()];
        assert!(matches!(solver.solve(&obs, Some(&w), None, &[]), Err(IkError::BadWeight { .. })));
        let t = JointTarget { joint: 99, position_m: Point3::origin(), weight: 1.0 };
        assert!(matches!(solver.solve(&obs, None, None, &[t]), Err(IkError::BadTarget { .. })));
        let short = SkeletonPose { root_position_m: Vector3::zeros(), rotations: vec![] };
        assert!(matches!(solver.solve(&obs, None, Some(&short), &[]), Err(IkError::BadStart(_))));
        let mut bad = s.clone();
        bad.skeleton.joints[2].parent = Some(4);
        assert!(matches!(IkSolver::new(&bad, IkOptions::default()), Err(IkError::InvalidSubject(_))));
        let mut bad = s.clone();
        bad.markers[0].segment = 40;
        assert!(matches!(IkSolver::new(&bad, IkOptions::default()), Err(IkError::InvalidSubject(_))));
        let mut bad = s;
        bad.skeleton.joints[3].kind = JointKind::Hinge { axis: Vector3::y_axis(), min_rad: 1.0, max_rad: 0.0 };
        assert!(matches!(IkSolver::new(&bad, IkOptions::default()), Err(IkError::InvalidSubject(_))));
    }
}
