//! Retargeting a motion to a character of other proportions (Gleicher, "Retargetting motion to new
//! characters", SIGGRAPH 1998).
//!
//! # What is done
//!
//! 1. **The character.** The target has the source's hierarchy (joint names, parents, channels) and
//!    its own bone vectors: the OFFSETs and End Sites of a character BVH matched by joint name, or an
//!    ASF skeleton's `direction * length` (see [`asf_joint_offsets`]). Position channels of non-root
//!    joints (Bandai Namco files carry every bone in them) are scaled by that bone's length ratio.
//! 2. **Foot contacts** ([`detect_contacts`]) on the *source*: per foot point (ankle and toe joints,
//!    found by name and by being the leaves of the leg chains, see [`find_feet`]) the height above that
//!    point's own lowest level and its speed, with hysteresis (separate enter and leave thresholds) and a
//!    minimum duration. Thresholds are fractions of the source's leg length, so they do not depend on the
//!    file's unit. The floor is the lowest level any point of the feet reaches in the source (Y up),
//!    unless given.
//! 3. **The starting motion** (Gleicher's "naive" retarget plus his root scaling): the source channels on
//!    the new skeleton, with the root translation scaled by the leg-length ratio `r` (horizontal about
//!    the origin, vertical about the floor, so the floor stays where it was).
//! 4. **Constraints.** During each contact the foot point stays at one *plant point*: the mean, over the
//!    contact, of that point's position in the starting motion (raised to the floor if below). That is
//!    the source's plant point scaled by `r` for a uniformly scaled character, and for any character it is
//!    a point that the character's own foot geometry can hold: two points of one foot planted at once
//!    (ankle and toe) get plant points the foot can reach together, which scaling the source's points by
//!    the leg ratio does not give when the foot is scaled differently from the leg. Every joint and End
//!    Site stays above the floor at every frame (an inequality). Optional hand targets: a joint at a frame
//!    at a given point.
//! 5. **Space-time solve** ([`retarget`]): per degree of freedom (the rotation channels of every joint
//!    that moves a constrained point, and the position channels of the root chain) a uniform cubic
//!    B-spline displacement map added to the starting channels. Its coefficients minimise
//!    `alpha * sum w c^2 + beta * sum w (second difference of c)^2` (close to the original and smooth)
//!    subject to the constraints, by an augmented Lagrangian with Gauss-Newton steps on the analytic
//!    Jacobians of the constrained points with respect to the channel values (forward kinematics from
//!    [`crate::motion::rotation`]). The normal matrix is banded (a frame touches four knots), so each step
//!    is a banded Cholesky solve. The map is built coarse to fine (Lee and Shin's hierarchy): knots every
//!    ~0.2 s first, then each finer level (half the spacing, down to one knot per frame) solves what is
//!    left, so the constraints end up met to `tolerance * leg length` while most of the change is smooth.
//!
//! Rotation channels are displaced as the Euler values they are (Gleicher's displacement of the
//! parameter vector); angles are never wrapped, so a displacement cannot jump by a turn.

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Point3, Vector3};

use crate::formats::asf_amc::Asf;
use crate::formats::bvh::Bvh;
use crate::motion::rotation::{euler_to_quat, joint_channels, world_positions, world_transforms, JointChannels};

/// Why a motion cannot be retargeted: what is wrong and what to do.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct RetargetError(pub String);

fn err<T>(msg: impl Into<String>) -> Result<T, RetargetError> {
    Err(RetargetError(msg.into()))
}

/// A point of the body: a joint's origin or its End Site.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct BodyPoint {
    /// Joint index in [`Bvh::joints`].
    pub joint: usize,
    /// `true`: the joint's End Site; `false`: the joint's origin.
    pub end_site: bool,
}

/// Contact detection thresholds. Lengths are fractions of the source's leg length `L`, speeds fractions of
/// `L` per second, so one set works for files in cm, inches or metres.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ContactParams {
    /// A contact may start when the point is at most this high above its own lowest level (x L).
    pub enter_height: f64,
    /// A contact ends when the point rises above this (x L); above `enter_height` (hysteresis).
    pub leave_height: f64,
    /// A contact may start when the point is slower than this (x L per s).
    pub enter_speed: f64,
    /// A contact ends when the point is faster than this (x L per s); above `enter_speed`.
    pub leave_speed: f64,
    /// Contacts shorter than this (seconds) are dropped.
    pub min_duration_s: f64,
}

impl Default for ContactParams {
    /// For a leg of ~0.9 m: enter below 4.5 cm and 0.27 m/s, leave above 7 cm or 0.54 m/s, at least 0.1 s.
    /// A walking foot in stance moves at under 0.1 m/s (capture noise) and swings at 2-5 m/s; an ankle in
    /// stance sits 6-9 cm above the floor but within 2-3 cm of its own lowest level.
    fn default() -> Self {
        ContactParams {
            enter_height: 0.05,
            leave_height: 0.08,
            enter_speed: 0.3,
            leave_speed: 0.6,
            min_duration_s: 0.1,
        }
    }
}

/// A hand (or any joint) target: the joint's origin at `frame` is to be at `position`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct HandTarget {
    /// Joint index.
    pub joint: usize,
    /// 0-based frame.
    pub frame: usize,
    /// World position, in the file's length unit.
    pub position: [f64; 3],
}

/// Options of [`retarget`].
#[derive(Debug, Clone, PartialEq)]
pub struct RetargetOptions {
    /// Foot joints by name (ankle and toe of each leg, in any order); `None` finds them ([`find_feet`]).
    pub feet: Option<Vec<String>>,
    /// Floor height (Y); `None`: the source's lowest foot level.
    pub floor: Option<f64>,
    /// Hand targets.
    pub hands: Vec<HandTarget>,
    /// Contact detection thresholds.
    pub contact: ContactParams,
    /// Constraints are met to this fraction of the target's leg length (1e-5: 0.01 mm for a 0.9 m leg).
    pub tolerance: f64,
    /// Knot spacing of the coarsest displacement level, seconds.
    pub coarse_knot_s: f64,
}

impl Default for RetargetOptions {
    fn default() -> Self {
        RetargetOptions {
            feet: None,
            floor: None,
            hands: Vec::new(),
            contact: ContactParams::default(),
            tolerance: 1e-5,
            coarse_knot_s: 0.2,
        }
    }
}

/// One foot contact and how well it is held.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ContactReport {
    /// Foot joint name.
    pub point: String,
    /// Index of the point in [`RetargetReport::feet`].
    pub foot: usize,
    /// First frame of the contact.
    pub start: usize,
    /// One past the last frame.
    pub end: usize,
    /// The plant point (target units).
    pub plant: [f64; 3],
    /// Largest distance of the foot from the plant point in the result (target units).
    pub slide: f64,
    /// In the naive retarget (the source channels unchanged on the new skeleton): largest distance from
    /// its own mean position over the contact.
    pub naive_slide: f64,
    /// In the source: largest distance from the source's own mean position over the contact.
    pub source_slide: f64,
}

/// Per displacement level: knot spacing, iterations, the largest constraint violation after it.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LevelReport {
    /// Knot spacing, frames.
    pub knot_spacing: usize,
    /// Degrees of freedom solved.
    pub dofs: usize,
    /// Unknowns (knots x dofs).
    pub unknowns: usize,
    /// Augmented-Lagrangian iterations.
    pub iterations: usize,
    /// Largest violation after the level (target units).
    pub max_violation: f64,
}

/// What [`retarget`] did and how well the constraints are met. Lengths in the file's unit unless
/// named `_m`.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct RetargetReport {
    /// Foot joints used.
    pub feet: Vec<String>,
    /// Source leg length (LCA of the feet to the ankle, sum of bone lengths).
    pub source_leg_length: f64,
    /// Target leg length.
    pub target_leg_length: f64,
    /// Target over source leg length: the root translation's scale.
    pub leg_ratio: f64,
    /// Floor height (Y).
    pub floor: f64,
    /// Every contact.
    pub contacts: Vec<ContactReport>,
    /// Largest foot slide over all contacts, result.
    pub max_slide: f64,
    /// Largest foot slide, naive retarget (source channels unchanged on the new skeleton).
    pub naive_max_slide: f64,
    /// Deepest point below the floor over all points and frames, result (0 when none is below).
    pub max_penetration: f64,
    /// The same for the naive retarget.
    pub naive_max_penetration: f64,
    /// Per hand target: distance from its target in the result.
    pub hand_errors: Vec<f64>,
    /// RMS change of the rotation channels from the source, degrees.
    pub rms_rotation_change_deg: f64,
    /// Largest change of a rotation channel, degrees.
    pub max_rotation_change_deg: f64,
    /// RMS change of the root position channels from the scaled root.
    pub rms_root_change: f64,
    /// Largest change of a root position channel from the scaled root.
    pub max_root_change: f64,
    /// Largest constraint violation left (target units).
    pub max_violation: f64,
    /// The displacement levels, coarse to fine.
    pub levels: Vec<LevelReport>,
}

// ---------------------------------------------------------------------------------------------------
// Skeletons

/// Bone vectors of a character by joint name: `(OFFSET, End Site)`.
pub type JointOffsets = BTreeMap<String, ([f64; 3], Option<[f64; 3]>)>;

/// The OFFSETs and End Sites of a character BVH by joint name.
pub fn bvh_joint_offsets(character: &Bvh) -> JointOffsets {
    character.joints.iter().map(|j| (j.name.clone(), (j.offset, j.end_site))).collect()
}

/// CMU's BVH joint names (the cgspeed conversion) for the ASF bones of the CMU skeletons, so a CMU BVH
/// motion can be retargeted to a CMU ASF skeleton.
const CMU_BVH_NAMES: &[(&str, &str)] = &[
    ("lhipjoint", "LHipJoint"),
    ("lfemur", "LeftHip"),
    ("ltibia", "LeftKnee"),
    ("lfoot", "LeftAnkle"),
    ("ltoes", "LeftToe"),
    ("rhipjoint", "RHipJoint"),
    ("rfemur", "RightHip"),
    ("rtibia", "RightKnee"),
    ("rfoot", "RightAnkle"),
    ("rtoes", "RightToe"),
    ("lowerback", "lowerback"),
    ("upperback", "Chest"),
    ("thorax", "Chest2"),
    ("lowerneck", "lowerneck"),
    ("upperneck", "Neck"),
    ("head", "Head"),
    ("lclavicle", "LeftCollar"),
    ("lhumerus", "LeftShoulder"),
    ("lradius", "LeftElbow"),
    ("lwrist", "LeftWrist"),
    ("lhand", "lhand"),
    ("lfingers", "LFingers"),
    ("lthumb", "LThumb"),
    ("rclavicle", "RightCollar"),
    ("rhumerus", "RightShoulder"),
    ("rradius", "RightElbow"),
    ("rwrist", "RightWrist"),
    ("rhand", "rhand"),
    ("rfingers", "RFingers"),
    ("rthumb", "RThumb"),
];

/// The bone vectors of an ASF skeleton as BVH joint offsets by name, under the usual ASF -> BVH
/// mapping: one joint per bone, at the bone's start; its OFFSET is the parent bone's
/// `direction * length` (zero for bones hanging from the root, which start at the root), and a bone
/// without children gets its own `direction * length` as End Site. ASF directions are in the global
/// rest pose, which is the BVH frame of a converted file whose rest pose has all rotations zero (as in
/// CMU's cgspeed BVHs). Lengths stay in the ASF's length unit. Each bone is listed under its ASF name,
/// and the CMU bones also under their cgspeed BVH names (`lfemur` as `LeftHip`, ...); the root as
/// `root` and `Hips`.
pub fn asf_joint_offsets(asf: &Asf) -> JointOffsets {
    let vector = |b: usize| -> [f64; 3] {
        let bone = &asf.bones[b];
        [bone.direction[0] * bone.length, bone.direction[1] * bone.length, bone.direction[2] * bone.length]
    };
    let mut out = JointOffsets::new();
    out.insert("root".to_string(), (asf.root.position, None));
    out.insert("Hips".to_string(), (asf.root.position, None));
    for (i, bone) in asf.bones.iter().enumerate() {
        let offset = match bone.parent {
            Some(p) if p < asf.bones.len() => vector(p),
            _ => [0.0; 3],
        };
        let leaf = !asf.bones.iter().any(|b| b.parent == Some(i));
        let end = leaf.then(|| vector(i));
        out.insert(bone.name.clone(), (offset, end));
        if let Some((_, bvh)) = CMU_BVH_NAMES.iter().find(|(a, _)| *a == bone.name) {
            out.insert((*bvh).to_string(), (offset, end));
        }
    }
    out
}

/// The source's hierarchy with the character's bone vectors (no frames): every source joint must be in
/// `offsets` by name. A source End Site the character lacks is scaled by its joint's bone ratio.
pub fn character_skeleton(source: &Bvh, offsets: &JointOffsets) -> Result<Bvh, RetargetError> {
    let mut out = Bvh { joints: source.joints.clone(), frame_time_s: source.frame_time_s, frames: Vec::new() };
    let missing: Vec<&str> =
        source.joints.iter().filter(|j| !offsets.contains_key(&j.name)).map(|j| j.name.as_str()).collect();
    if !missing.is_empty() {
        let shown: Vec<&str> = missing.iter().take(8).copied().collect();
        return err(format!(
            "the character has no joint{} {} of the motion ({} of {} missing): it must have the motion's \
             hierarchy with the same joint names",
            if missing.len() > 1 { "s" } else { "" },
            shown.join(", "),
            missing.len(),
            source.joints.len()
        ));
    }
    for j in out.joints.iter_mut() {
        if let Some((offset, end)) = offsets.get(&j.name) {
            let ratio = length_ratio(j.offset, *offset);
            j.offset = *offset;
            if let Some(e) = j.end_site {
                j.end_site = Some(end.unwrap_or([e[0] * ratio, e[1] * ratio, e[2] * ratio]));
            }
        }
    }
    Ok(out)
}

/// [`character_skeleton`] from a character BVH, also checking that each joint's parent has the same name.
pub fn character_from_bvh(source: &Bvh, character: &Bvh) -> Result<Bvh, RetargetError> {
    for j in &source.joints {
        let Some(c) = character.joint_index(&j.name) else { continue };
        let sp = j.parent.map(|p| source.joints[p].name.as_str());
        let cp = character.joints[c].parent.map(|p| character.joints[p].name.as_str());
        if sp != cp {
            return err(format!(
                "joint `{}` hangs from `{}` in the motion but from `{}` in the character: the hierarchies \
                 must be the same",
                j.name,
                sp.unwrap_or("(root)"),
                cp.unwrap_or("(root)")
            ));
        }
    }
    character_skeleton(source, &bvh_joint_offsets(character))
}

/// A finite number above zero (`false` for NaN).
fn positive(x: f64) -> bool {
    x > 0.0 && x.is_finite()
}

fn norm3(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn length_ratio(from: [f64; 3], to: [f64; 3]) -> f64 {
    let a = norm3(from);
    if a > 1e-12 {
        norm3(to) / a
    } else {
        1.0
    }
}

// ---------------------------------------------------------------------------------------------------
// Hierarchy helpers

struct Tree {
    parent: Vec<Option<usize>>,
    /// `anc[j][i]`: `i` is `j` or an ancestor of `j`.
    anc: Vec<Vec<bool>>,
    /// Index of each joint's End Site among the world positions, if it has one.
    end_index: Vec<Option<usize>>,
    channels: Vec<JointChannels>,
}

impl Tree {
    #[allow(clippy::needless_range_loop)]
    fn new(bvh: &Bvh) -> Tree {
        let n = bvh.joints.len();
        let parent: Vec<Option<usize>> = bvh.joints.iter().map(|j| j.parent).collect();
        let mut anc = vec![vec![false; n]; n];
        for j in 0..n {
            let mut k = Some(j);
            while let Some(i) = k {
                anc[j][i] = true;
                k = parent[i].filter(|&p| p < i);
            }
        }
        let mut end_index = vec![None; n];
        let mut next = n;
        for (j, joint) in bvh.joints.iter().enumerate() {
            if joint.end_site.is_some() {
                end_index[j] = Some(next);
                next += 1;
            }
        }
        let channels = bvh.joints.iter().map(joint_channels).collect();
        Tree { parent, anc, end_index, channels }
    }

    fn point_index(&self, p: BodyPoint) -> usize {
        if p.end_site {
            self.end_index[p.joint].unwrap_or(p.joint)
        } else {
            p.joint
        }
    }

    fn all_points(&self) -> Vec<BodyPoint> {
        let n = self.parent.len();
        let mut v: Vec<BodyPoint> = (0..n).map(|joint| BodyPoint { joint, end_site: false }).collect();
        v.extend((0..n).filter(|&j| self.end_index[j].is_some()).map(|joint| BodyPoint { joint, end_site: true }));
        v
    }

    fn lca(&self, joints: &[usize]) -> Option<usize> {
        let first = *joints.first()?;
        let mut k = Some(first);
        while let Some(i) = k {
            if joints.iter().all(|&j| self.anc[j][i]) {
                return Some(i);
            }
            k = self.parent[i];
        }
        None
    }

    fn depth(&self, j: usize) -> usize {
        self.anc[j].iter().filter(|&&a| a).count()
    }
}

fn point_name(bvh: &Bvh, p: BodyPoint) -> String {
    let name = bvh.joints.get(p.joint).map(|j| j.name.as_str()).unwrap_or("?");
    if p.end_site {
        format!("{name}/End Site")
    } else {
        name.to_string()
    }
}

// ---------------------------------------------------------------------------------------------------
// Feet and contacts

/// The legs found: per leg its foot joints (shallowest first: ankle, then toe), and the joint where the
/// legs meet (lowest common ancestor of all feet, the pelvis).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Feet {
    /// Per leg, the foot joints, ankle first.
    pub legs: Vec<Vec<usize>>,
    /// The lowest common ancestor of the feet.
    pub pelvis: usize,
}

fn is_foot_name(name: &str) -> bool {
    let n = name.to_ascii_lowercase();
    ["foot", "ankle", "toe", "heel", "ball"].iter().any(|p| n.contains(p))
}

/// The foot joints: given by name, or those whose names look like feet (Foot, Ankle, Toe, ToeBase,
/// Heel, Ball; case-insensitive) grouped into legs by the pelvis's child they hang from. Per leg the
/// shallowest such joint (the ankle) and the deepest one on its chain (the toe, a leaf of the leg or its
/// last joint) are kept.
pub fn find_feet(bvh: &Bvh, names: Option<&[String]>) -> Result<Feet, RetargetError> {
    let tree = Tree::new(bvh);
    let candidates: Vec<usize> = match names {
        Some(names) => {
            let mut v = Vec::new();
            for n in names {
                match bvh.joint_index(n.trim()) {
                    Some(j) => v.push(j),
                    None => {
                        return err(format!(
                            "--feet: no joint `{}` in the motion (its joints: {})",
                            n.trim(),
                            bvh.joints.iter().map(|j| j.name.as_str()).collect::<Vec<_>>().join(", ")
                        ))
                    }
                }
            }
            v
        }
        None => (0..bvh.joints.len()).filter(|&j| is_foot_name(&bvh.joints[j].name)).collect(),
    };
    if candidates.is_empty() {
        return err("no foot joints found by name (Foot, Ankle, Toe, ToeBase): give them with --feet NAME,NAME");
    }
    let Some(pelvis) = tree.lca(&candidates) else {
        return err("the foot joints are in different skeletons (several ROOTs): give one skeleton's feet with --feet");
    };
    // Group by the pelvis's child each hangs from.
    let mut groups: BTreeMap<usize, Vec<usize>> = BTreeMap::new();
    for &c in &candidates {
        if c == pelvis {
            if names.is_some() {
                return err(format!(
                    "--feet: `{}` is above the other feet; give the ankle and toe joints of each leg",
                    bvh.joints[c].name
                ));
            }
            continue;
        }
        let mut k = c;
        while let Some(p) = tree.parent[k] {
            if p == pelvis {
                break;
            }
            k = p;
        }
        groups.entry(k).or_default().push(c);
    }
    let mut legs = Vec::new();
    for (_, mut g) in groups {
        g.sort_by_key(|&j| (tree.depth(j), j));
        g.dedup();
        if names.is_some() {
            legs.push(g);
            continue;
        }
        let ankle = g[0];
        // The deepest candidate on the ankle's chain.
        let toe = g.iter().copied().filter(|&j| tree.anc[j][ankle]).max_by_key(|&j| (tree.depth(j), usize::MAX - j));
        match toe {
            Some(t) if t != ankle => legs.push(vec![ankle, t]),
            _ => legs.push(vec![ankle]),
        }
    }
    if legs.is_empty() {
        return err("no foot joints below the pelvis: give the ankle and toe joints with --feet NAME,NAME");
    }
    Ok(Feet { legs, pelvis })
}

/// Contact intervals `[start, end)` of one point's track: height above the track's own lowest level
/// and speed (central differences), each against an enter and a leave threshold (hysteresis), then
/// contacts shorter than the minimum duration dropped. `scale` is the leg length that the thresholds
/// are fractions of; `dt` seconds per frame; Y is up.
#[allow(clippy::needless_range_loop)]
pub fn detect_contacts(track: &[Point3<f64>], dt: f64, scale: f64, params: &ContactParams) -> Vec<(usize, usize)> {
    let n = track.len();
    if n < 2 || !positive(dt) || !positive(scale) {
        return Vec::new();
    }
    let base = track.iter().map(|p| p.y).fold(f64::INFINITY, f64::min);
    let speed = |t: usize| -> f64 {
        let (a, b) = (t.saturating_sub(1), (t + 1).min(n - 1));
        (track[b] - track[a]).norm() / (dt * (b - a) as f64)
    };
    let min_frames = ((params.min_duration_s / dt).ceil() as usize).max(2);
    let mut out = Vec::new();
    let mut start: Option<usize> = None;
    for t in 0..n {
        let h = (track[t].y - base) / scale;
        let v = speed(t) / scale;
        match start {
            None => {
                if h <= params.enter_height && v <= params.enter_speed {
                    start = Some(t);
                }
            }
            Some(s) => {
                if h > params.leave_height || v > params.leave_speed {
                    if t - s >= min_frames {
                        out.push((s, t));
                    }
                    start = None;
                }
            }
        }
    }
    if let Some(s) = start {
        if n - s >= min_frames {
            out.push((s, n));
        }
    }
    out
}

// ---------------------------------------------------------------------------------------------------
// Degrees of freedom and Jacobians

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum DofKind {
    /// The `k`-th rotation channel of the joint.
    Rot(usize),
    /// A position channel along this axis.
    Pos(usize),
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Dof {
    joint: usize,
    column: usize,
    kind: DofKind,
}

impl Dof {
    /// Whether this channel moves the point.
    fn moves(&self, tree: &Tree, p: BodyPoint) -> bool {
        match self.kind {
            DofKind::Rot(_) => {
                (p.end_site && p.joint == self.joint) || (p.joint != self.joint && tree.anc[p.joint][self.joint])
            }
            DofKind::Pos(_) => tree.anc[p.joint][self.joint],
        }
    }
}

/// Per frame, per dof: the world axis the channel turns about or moves along, and the pivot.
struct DofFrames {
    axis: Vec<Vector3<f64>>,
    pivot: Vec<Vector3<f64>>,
}

fn unit(axis: usize) -> Vector3<f64> {
    let mut v = Vector3::zeros();
    v[axis.min(2)] = 1.0;
    v
}

fn dof_frames(tree: &Tree, row: &[f64], world: &[Isometry3<f64>], dofs: &[Dof]) -> DofFrames {
    let mut axis = Vec::with_capacity(dofs.len());
    let mut pivot = Vec::with_capacity(dofs.len());
    for d in dofs {
        let parent_rot = tree.parent[d.joint].and_then(|p| world.get(p)).map(|w| w.rotation);
        let apply = |v: Vector3<f64>| parent_rot.map_or(v, |r| r * v);
        match d.kind {
            DofKind::Rot(k) => {
                let ch = &tree.channels[d.joint];
                let vals: Vec<f64> =
                    ch.rotation_columns[..k].iter().map(|&c| row.get(c).copied().unwrap_or(0.0)).collect();
                let partial = euler_to_quat(&ch.rotation_axes[..k], &vals);
                axis.push(apply(partial * unit(ch.rotation_axes[k])));
                pivot.push(world.get(d.joint).map_or(Vector3::zeros(), |w| w.translation.vector));
            }
            DofKind::Pos(a) => {
                axis.push(apply(unit(a)));
                pivot.push(Vector3::zeros());
            }
        }
    }
    DofFrames { axis, pivot }
}

/// d(point)/d(channel value) for each dof: rotation channels per degree, position channels per unit.
fn point_jacobian(
    tree: &Tree,
    frames: &DofFrames,
    dofs: &[Dof],
    p: BodyPoint,
    pos: &Vector3<f64>,
) -> Vec<Vector3<f64>> {
    dofs.iter()
        .enumerate()
        .map(|(i, d)| {
            if !d.moves(tree, p) {
                return Vector3::zeros();
            }
            match d.kind {
                DofKind::Rot(_) => frames.axis[i].cross(&(pos - frames.pivot[i])) * (std::f64::consts::PI / 180.0),
                DofKind::Pos(_) => frames.axis[i],
            }
        })
        .collect()
}

// ---------------------------------------------------------------------------------------------------
// Banded symmetric positive definite systems

/// A symmetric banded matrix, lower band stored row by row: `data[i * (bw + 1) + (i - j)]` for
/// `i - bw <= j <= i`.
struct Banded {
    n: usize,
    bw: usize,
    data: Vec<f64>,
}

impl Banded {
    fn new(n: usize, bw: usize) -> Banded {
        Banded { n, bw, data: vec![0.0; n * (bw + 1)] }
    }

    /// Adds `v` at (i, j) (and by symmetry (j, i)); entries outside the band are ignored.
    fn add(&mut self, i: usize, j: usize, v: f64) {
        let (i, j) = if i >= j { (i, j) } else { (j, i) };
        if i - j <= self.bw && i < self.n {
            self.data[i * (self.bw + 1) + (i - j)] += v;
        }
    }

    /// Solves `A x = b` in place of `b` by banded Cholesky; `false` when `A` is not positive definite.
    #[allow(clippy::needless_range_loop)]
    fn solve(mut self, b: &mut [f64]) -> bool {
        let (n, bw) = (self.n, self.bw);
        let w = bw + 1;
        for j in 0..n {
            let lo = j.saturating_sub(bw);
            let mut s = self.data[j * w];
            for k in lo..j {
                let l = self.data[j * w + (j - k)];
                s -= l * l;
            }
            if !positive(s) {
                return false;
            }
            let d = s.sqrt();
            self.data[j * w] = d;
            for i in j + 1..(j + bw + 1).min(n) {
                let lo_i = i.saturating_sub(bw).max(lo);
                let mut s = self.data[i * w + (i - j)];
                for k in lo_i..j {
                    s -= self.data[i * w + (i - k)] * self.data[j * w + (j - k)];
                }
                self.data[i * w + (i - j)] = s / d;
            }
        }
        // Forward: L y = b.
        for i in 0..n {
            let lo = i.saturating_sub(bw);
            let mut s = b[i];
            for k in lo..i {
                s -= self.data[i * w + (i - k)] * b[k];
            }
            b[i] = s / self.data[i * w];
        }
        // Back: L^T x = y.
        for i in (0..n).rev() {
            let mut s = b[i];
            for k in i + 1..(i + bw + 1).min(n) {
                s -= self.data[k * w + (k - i)] * b[k];
            }
            b[i] = s / self.data[i * w];
        }
        true
    }
}

// ---------------------------------------------------------------------------------------------------
// Uniform cubic B-splines

/// The knot of a frame and the four basis weights: `d(t) = sum_m w[m] c[knot + m]`.
fn basis(frame: usize, spacing: usize, knots: usize) -> (usize, [f64; 4]) {
    let u = frame as f64 / spacing as f64;
    let i = (u.floor() as usize).min(knots.saturating_sub(4));
    let s = u - i as f64;
    let s2 = s * s;
    let s3 = s2 * s;
    (
        i,
        [
            (1.0 - s) * (1.0 - s) * (1.0 - s) / 6.0,
            (3.0 * s3 - 6.0 * s2 + 4.0) / 6.0,
            (-3.0 * s3 + 3.0 * s2 + 3.0 * s + 1.0) / 6.0,
            s3 / 6.0,
        ],
    )
}

fn knot_count(frames: usize, spacing: usize) -> usize {
    frames.saturating_sub(1) / spacing + 4
}

// ---------------------------------------------------------------------------------------------------
// The solver

/// An equality: `point` at `frame` at `target`.
#[derive(Debug, Clone)]
struct Equality {
    frame: usize,
    point: BodyPoint,
    target: Vector3<f64>,
}

/// The constrained problem on the target skeleton.
struct Problem<'a> {
    skel: &'a Bvh,
    tree: Tree,
    equalities: Vec<Equality>,
    /// Points kept above the floor.
    floor_points: Vec<BodyPoint>,
    /// Floor level the points are held above (floor plus a small margin).
    floor: f64,
    /// Joints whose channels may not move (constant root-chain joints above the pelvis).
    frozen: Vec<bool>,
    /// Joints whose position channels are degrees of freedom (the root chain).
    position_dof_joints: Vec<bool>,
    /// Length scale (target leg length).
    scale: f64,
    tol: f64,
}

/// Solver weights: the regulariser is small against the constraints so each Gauss-Newton step goes most
/// of the way; the augmented Lagrangian makes the fixed point exact whatever the ratio.
const ALPHA: f64 = 1e-4;
/// Smoothness (second differences of the coefficients) against the size term.
const BETA: f64 = 1e-2;
/// Penalty weight of the augmented Lagrangian (constraint residuals in length units, as the regulariser).
const MU: f64 = 1.0;
/// Multiplier updates of the exact level.
const MAX_OUTER: usize = 30;
/// Gauss-Newton steps per multiplier update.
const MAX_INNER: usize = 3;

impl<'a> Problem<'a> {
    fn dofs(&self, extra_points: &[BodyPoint]) -> Vec<Dof> {
        let mut pts: Vec<BodyPoint> = self.equalities.iter().map(|e| e.point).collect();
        pts.extend_from_slice(extra_points);
        pts.sort_by_key(|p| (p.joint, p.end_site));
        pts.dedup();
        let mut out = Vec::new();
        for (j, ch) in self.tree.channels.iter().enumerate() {
            if self.frozen[j] {
                continue;
            }
            for (k, &c) in ch.rotation_columns.iter().enumerate() {
                let d = Dof { joint: j, column: c, kind: DofKind::Rot(k) };
                if pts.iter().any(|&p| d.moves(&self.tree, p)) {
                    out.push(d);
                }
            }
            if self.position_dof_joints[j] {
                for (k, &c) in ch.position_columns.iter().enumerate() {
                    let d = Dof { joint: j, column: c, kind: DofKind::Pos(ch.position_axes[k]) };
                    if pts.iter().any(|&p| d.moves(&self.tree, p)) {
                        out.push(d);
                    }
                }
            }
        }
        out
    }

    /// Largest violation of the motion: equalities (distance) and the floor (depth below it).
    fn violation(&self, rows: &[Vec<f64>]) -> (f64, Vec<BodyPoint>) {
        let mut worst: f64 = 0.0;
        let mut below = Vec::new();
        let mut eq = self.equalities.iter().peekable();
        for (t, row) in rows.iter().enumerate() {
            let pos = world_positions(self.skel, row);
            for e in self.equalities.iter().filter(|e| e.frame == t) {
                let p = pos[self.tree.point_index(e.point)].coords;
                worst = worst.max((p - e.target).norm());
            }
            for &q in &self.floor_points {
                let h = pos[self.tree.point_index(q)].y - self.floor;
                if h < 0.0 {
                    worst = worst.max(-h);
                    below.push(q);
                }
            }
        }
        let _ = eq.peek();
        below.sort_by_key(|p| (p.joint, p.end_site));
        below.dedup();
        (worst, below)
    }

    /// The augmented Lagrangian's constraint part at the current motion: its value and, when `grad` is
    /// given, its gradient and Gauss-Newton Hessian over the spline coefficients.
    #[allow(clippy::too_many_arguments)]
    fn constraint_terms(
        &self,
        rows: &[Vec<f64>],
        dofs: &[Dof],
        spacing: usize,
        knots: usize,
        eq_by_frame: &[Vec<usize>],
        lam_eq: &[Vector3<f64>],
        lam_floor: &[f64],
        mut grad: Option<(&mut Banded, &mut [f64])>,
    ) -> f64 {
        let nd = dofs.len();
        let npts = self.floor_points.len();
        let mut phi = 0.0;
        let mut m = vec![0.0; nd * nd];
        let mut v = vec![0.0; nd];
        for (t, row) in rows.iter().enumerate() {
            let world = world_transforms(self.skel, row);
            let pos = world_positions(self.skel, row);
            let want = grad.is_some();
            if want {
                m.iter_mut().for_each(|e| *e = 0.0);
                v.iter_mut().for_each(|e| *e = 0.0);
            }
            let mut any = false;
            let mut frames_of_dofs: Option<DofFrames> = None;
            for &ei in &eq_by_frame[t] {
                let e = &self.equalities[ei];
                let p = pos[self.tree.point_index(e.point)].coords;
                let r = p - e.target;
                phi += lam_eq[ei].dot(&r) + 0.5 * MU * r.norm_squared();
                if !want {
                    continue;
                }
                let df = frames_of_dofs.get_or_insert_with(|| dof_frames(&self.tree, row, &world, dofs));
                let jac = point_jacobian(&self.tree, df, dofs, e.point, &p);
                let force = lam_eq[ei] + r * MU;
                for a in 0..nd {
                    v[a] += jac[a].dot(&force);
                    for b in 0..=a {
                        m[a * nd + b] += MU * jac[a].dot(&jac[b]);
                    }
                }
                any = true;
            }
            for (qi, &q) in self.floor_points.iter().enumerate() {
                let p = pos[self.tree.point_index(q)].coords;
                let hq = p.y - self.floor;
                let lam = lam_floor[t * npts + qi];
                if lam - MU * hq <= 0.0 {
                    phi -= lam * lam / (2.0 * MU);
                    continue;
                }
                phi += -lam * hq + 0.5 * MU * hq * hq;
                if !want {
                    continue;
                }
                let df = frames_of_dofs.get_or_insert_with(|| dof_frames(&self.tree, row, &world, dofs));
                let jac = point_jacobian(&self.tree, df, dofs, q, &p);
                let force = -(lam - MU * hq);
                for a in 0..nd {
                    v[a] += jac[a].y * force;
                    for b in 0..=a {
                        m[a * nd + b] += MU * jac[a].y * jac[b].y;
                    }
                }
                any = true;
            }
            let Some((h, g)) = grad.as_mut() else { continue };
            if !any {
                continue;
            }
            let (k0, w) = basis(t, spacing, knots);
            for (ma, wa) in w.iter().enumerate() {
                for a in 0..nd {
                    let i = (k0 + ma) * nd + a;
                    g[i] += wa * v[a];
                    for (mb, wb) in w.iter().enumerate().take(ma + 1) {
                        let top = if mb == ma { a + 1 } else { nd };
                        for b in 0..top {
                            let j = (k0 + mb) * nd + b;
                            let mab = if a >= b { m[a * nd + b] } else { m[b * nd + a] };
                            if mab != 0.0 {
                                h.add(i, j, wa * wb * mab);
                            }
                        }
                    }
                }
            }
        }
        phi
    }

    /// One displacement level with knots every `spacing` frames, added to `rows`. Coarse levels minimise
    /// the penalty form (the constraints cannot all be met with few knots: the best compromise is wanted,
    /// not growing multipliers); the finest level (`exact`) runs the augmented Lagrangian to meet them.
    fn solve_level(
        &self,
        rows: &mut [Vec<f64>],
        spacing: usize,
        exact: bool,
        extra_points: &[BodyPoint],
        progress: &mut dyn FnMut(&str),
    ) -> LevelReport {
        let frames = rows.len();
        let dofs = self.dofs(extra_points);
        let nd = dofs.len();
        let knots = knot_count(frames, spacing);
        let n = knots * nd;
        let mut report =
            LevelReport { knot_spacing: spacing, dofs: nd, unknowns: n, iterations: 0, max_violation: 0.0 };
        if nd == 0 || frames == 0 {
            report.max_violation = self.violation(rows).0;
            return report;
        }
        // Per-dof weight: degrees count as the arc they move a point one leg length away.
        let rot_w = (self.scale * std::f64::consts::PI / 180.0).powi(2);
        let weight: Vec<f64> =
            dofs.iter().map(|d| if matches!(d.kind, DofKind::Rot(_)) { rot_w } else { 1.0 }).collect();
        let base: Vec<Vec<f64>> = rows.to_vec();
        let mut x = vec![0.0; n];
        let mut lam_eq = vec![Vector3::zeros(); self.equalities.len()];
        let npts = self.floor_points.len();
        let mut lam_floor = vec![0.0; frames * npts];
        let mut eq_by_frame: Vec<Vec<usize>> = vec![Vec::new(); frames];
        for (i, e) in self.equalities.iter().enumerate() {
            if e.frame < frames {
                eq_by_frame[e.frame].push(i);
            }
        }
        let bw = 4 * nd - 1;
        let apply = |x: &[f64], rows: &mut [Vec<f64>]| {
            for (t, row) in rows.iter_mut().enumerate() {
                let (k0, w) = basis(t, spacing, knots);
                for (di, d) in dofs.iter().enumerate() {
                    let mut v = base[t][d.column];
                    for (m, wm) in w.iter().enumerate() {
                        v += wm * x[(k0 + m) * nd + di];
                    }
                    row[d.column] = v;
                }
            }
        };
        // Regulariser: size and second differences of each dof's coefficients; value, and (h, g) terms.
        let regulariser = |x: &[f64], hg: Option<(&mut Banded, &mut [f64])>| -> f64 {
            let mut phi = 0.0;
            let mut hg = hg;
            for (di, &wd) in weight.iter().enumerate() {
                for k in 0..knots {
                    let i = k * nd + di;
                    phi += 0.5 * ALPHA * wd * x[i] * x[i];
                    if let Some((h, g)) = hg.as_mut() {
                        h.add(i, i, ALPHA * wd);
                        g[i] += ALPHA * wd * x[i];
                    }
                }
                for k in 1..knots.saturating_sub(1) {
                    let idx = [(k - 1) * nd + di, k * nd + di, (k + 1) * nd + di];
                    let c = [1.0, -2.0, 1.0];
                    let r: f64 = (0..3).map(|a| c[a] * x[idx[a]]).sum();
                    phi += 0.5 * BETA * ALPHA * wd * r * r;
                    if let Some((h, g)) = hg.as_mut() {
                        for a in 0..3 {
                            g[idx[a]] += BETA * ALPHA * wd * c[a] * r;
                            for b in 0..=a {
                                h.add(idx[a], idx[b], BETA * ALPHA * wd * c[a] * c[b]);
                            }
                        }
                    }
                }
            }
            phi
        };
        let mut last_report = std::time::Instant::now();
        let outer_max = if exact { MAX_OUTER } else { 1 };
        let mut trial: Vec<Vec<f64>> = rows.to_vec();
        for outer in 0..outer_max {
            for _inner in 0..MAX_INNER {
                let mut h = Banded::new(n, bw);
                let mut g = vec![0.0; n];
                let phi0 = regulariser(&x, Some((&mut h, &mut g)))
                    + self.constraint_terms(
                        rows,
                        &dofs,
                        spacing,
                        knots,
                        &eq_by_frame,
                        &lam_eq,
                        &lam_floor,
                        Some((&mut h, &mut g)),
                    );
                let mut step: Vec<f64> = g.iter().map(|v| -v).collect();
                if !h.solve(&mut step) {
                    break;
                }
                // Backtracking line search on the merit function.
                let mut t = 1.0;
                let mut accepted = false;
                let mut xt = x.clone();
                for _ in 0..8 {
                    for ((a, b), s) in xt.iter_mut().zip(&x).zip(&step) {
                        *a = b + t * s;
                    }
                    apply(&xt, &mut trial);
                    let phi = regulariser(&xt, None)
                        + self.constraint_terms(&trial, &dofs, spacing, knots, &eq_by_frame, &lam_eq, &lam_floor, None);
                    if phi <= phi0 {
                        accepted = true;
                        break;
                    }
                    t *= 0.5;
                }
                if !accepted {
                    break;
                }
                x.copy_from_slice(&xt);
                rows.iter_mut().zip(&trial).for_each(|(r, s)| r.copy_from_slice(s));
                let change = step.iter().map(|s| (t * s).abs()).fold(0.0, f64::max);
                if change < 1e-12 * (1.0 + self.scale) {
                    break;
                }
            }
            // Multiplier updates and the violation.
            let mut worst: f64 = 0.0;
            for (t, row) in rows.iter().enumerate() {
                let pos = world_positions(self.skel, row);
                for &ei in &eq_by_frame[t] {
                    let e = &self.equalities[ei];
                    let r = pos[self.tree.point_index(e.point)].coords - e.target;
                    if exact {
                        lam_eq[ei] += r * MU;
                    }
                    worst = worst.max(r.norm());
                }
                for (qi, &q) in self.floor_points.iter().enumerate() {
                    let hq = pos[self.tree.point_index(q)].y - self.floor;
                    if exact {
                        let l = &mut lam_floor[t * npts + qi];
                        *l = (*l - MU * hq).max(0.0);
                    }
                    worst = worst.max(-hq);
                }
            }
            report.iterations = outer + 1;
            report.max_violation = worst;
            if last_report.elapsed().as_secs_f64() >= 1.0 {
                progress(&format!(
                    "knots every {spacing} frames, {nd} dofs: iteration {} violation {:.3e}",
                    outer + 1,
                    worst
                ));
                last_report = std::time::Instant::now();
            }
            if worst <= self.tol {
                break;
            }
        }
        report
    }
}

// ---------------------------------------------------------------------------------------------------
// Retargeting

fn positions_of(bvh: &Bvh, rows: &[Vec<f64>]) -> Vec<Vec<Point3<f64>>> {
    rows.iter().map(|r| world_positions(bvh, r)).collect()
}

fn leg_length(bvh: &Bvh, pelvis: usize, ankle: usize) -> f64 {
    let mut len = 0.0;
    let mut k = ankle;
    while k != pelvis {
        len += norm3(bvh.joints[k].offset);
        match bvh.joints[k].parent {
            Some(p) => k = p,
            None => break,
        }
    }
    len
}

/// The displacement levels, coarse to fine: knots every `first_spacing` frames, halving down to one per
/// frame; the finest level is exact and is repeated (with the points found below the floor added to
/// the degrees of freedom) while that still helps.
fn solve_hierarchy(
    problem: &Problem<'_>,
    rows: &mut [Vec<f64>],
    first_spacing: usize,
    progress: &mut dyn FnMut(&str),
) -> Vec<LevelReport> {
    let mut spacings = Vec::new();
    let mut sp = first_spacing.max(1);
    while sp > 1 {
        spacings.push(sp);
        sp = sp.div_ceil(2);
    }
    spacings.push(1);
    let mut levels = Vec::new();
    let mut watch: Vec<BodyPoint> = problem.violation(rows).1;
    let mut exact_rounds = 0;
    let mut li = 0;
    loop {
        let spacing = spacings[li.min(spacings.len() - 1)];
        let exact = spacing == 1;
        let level = problem.solve_level(rows, spacing, exact, &watch, progress);
        let (worst, below) = problem.violation(rows);
        progress(&format!(
            "level: knots every {spacing} frames, {} dofs, {} iterations, largest violation {worst:.3e}",
            level.dofs, level.iterations
        ));
        levels.push(LevelReport { max_violation: worst, ..level });
        let mut new_points = false;
        for b in below {
            if !watch.contains(&b) {
                watch.push(b);
                new_points = true;
            }
        }
        if worst <= problem.tol {
            break;
        }
        if exact {
            exact_rounds += 1;
            if exact_rounds >= 3 || (!new_points && exact_rounds >= 2) {
                break;
            }
        }
        li += 1;
    }
    levels
}

/// Moves `source` onto `skeleton` (the source's hierarchy with the character's bone vectors, from
/// [`character_skeleton`]): the retargeted motion and the report. `progress` gets a line about every
/// second while solving.
pub fn retarget(
    source: &Bvh,
    skeleton: &Bvh,
    options: &RetargetOptions,
    progress: &mut dyn FnMut(&str),
) -> Result<(Bvh, RetargetReport), RetargetError> {
    if source.frames.is_empty() {
        return err("the motion has no frames: nothing to retarget");
    }
    if skeleton.joints.len() != source.joints.len()
        || skeleton
            .joints
            .iter()
            .zip(&source.joints)
            .any(|(a, b)| a.name != b.name || a.parent != b.parent || a.channels != b.channels)
    {
        return err("the character skeleton must be the motion's hierarchy (use character_skeleton)");
    }
    let width = source.channel_count();
    if let Some(t) = source.frames.iter().position(|r| r.len() != width) {
        return err(format!("frame {t} of the motion has the wrong number of values"));
    }
    if !positive(options.tolerance) || !positive(options.coarse_knot_s) {
        return err("the tolerance and the coarse knot spacing must be positive");
    }
    let frames = source.frames.len();
    let dt = if source.frame_time_s > 0.0 { source.frame_time_s } else { 1.0 / 30.0 };
    let tree = Tree::new(source);
    let feet = find_feet(source, options.feet.as_deref())?;
    let pelvis = feet.pelvis;
    let ankles: Vec<usize> = feet.legs.iter().map(|l| l[0]).collect();
    let src_leg: f64 = ankles.iter().map(|&a| leg_length(source, pelvis, a)).sum::<f64>() / ankles.len() as f64;
    let tgt_leg: f64 = ankles.iter().map(|&a| leg_length(skeleton, pelvis, a)).sum::<f64>() / ankles.len() as f64;
    if !positive(src_leg) || !positive(tgt_leg) {
        return err(format!(
            "the legs (from `{}` to the ankles) have zero length in the motion or the character: check the \
             OFFSETs, or give other foot joints with --feet",
            source.joints[pelvis].name
        ));
    }
    let ratio = tgt_leg / src_leg;
    for h in &options.hands {
        if h.joint >= source.joints.len() || h.frame >= frames {
            return err(format!(
                "hand target joint {} at frame {}: the motion has {} joints and {frames} frames",
                h.joint,
                h.frame,
                source.joints.len()
            ));
        }
    }

    // Source positions; the floor.
    let src_pos = positions_of(source, &source.frames);
    let foot_points: Vec<BodyPoint> =
        feet.legs.iter().flatten().map(|&joint| BodyPoint { joint, end_site: false }).collect();
    let all_points = tree.all_points();
    let in_feet = |p: &BodyPoint| foot_points.iter().any(|f| tree.anc[p.joint][f.joint]);
    let floor = match options.floor {
        Some(f) => f,
        None => src_pos
            .iter()
            .flat_map(|ps| {
                all_points.iter().filter(|p| in_feet(p)).map(|&p| ps[tree.point_index(p)].y).collect::<Vec<_>>()
            })
            .fold(f64::INFINITY, f64::min),
    };
    if !floor.is_finite() {
        return err("cannot find the floor: give it with --floor");
    }

    // The root chain: from the root to the pelvis. Joints above the pelvis whose channels never change are
    // frozen (a static world-origin root, as in the Bandai Namco files, would otherwise swing the body).
    let mut chain = vec![false; source.joints.len()];
    let mut k = Some(pelvis);
    while let Some(i) = k {
        chain[i] = true;
        k = tree.parent[i];
    }
    let mut frozen = vec![false; source.joints.len()];
    for (j, joint) in source.joints.iter().enumerate() {
        if chain[j] && j != pelvis {
            let cols = joint.channel_offset..joint.channel_offset + joint.channels.len();
            frozen[j] =
                cols.clone().all(|c| source.frames.iter().all(|r| r[c].to_bits() == source.frames[0][c].to_bits()));
        }
    }

    // The naive motion: source channels, root chain translation scaled by the leg ratio (the root's
    // vertical about the floor), other joints' position channels by their bone's ratio.
    let mut rows = source.frames.clone();
    for (j, joint) in source.joints.iter().enumerate() {
        let ch = &tree.channels[j];
        let bone = length_ratio(joint.offset, skeleton.joints[j].offset);
        for (&c, &axis) in ch.position_columns.iter().zip(&ch.position_axes) {
            for row in rows.iter_mut() {
                row[c] = if chain[j] {
                    if joint.parent.is_none() && axis == 1 {
                        floor + ratio * (row[c] - floor)
                    } else {
                        ratio * row[c]
                    }
                } else {
                    bone * row[c]
                };
            }
        }
    }
    let naive = rows.clone();
    let naive_pos = positions_of(skeleton, &naive);
    // The plain naive retarget, for the report: the source channels unchanged on the new skeleton (only
    // the bone-carrying position channels of non-root joints scaled, or the skeleton would not change).
    let mut plain = source.frames.clone();
    for (j, joint) in source.joints.iter().enumerate() {
        if chain[j] {
            continue;
        }
        let bone = length_ratio(joint.offset, skeleton.joints[j].offset);
        for &c in &tree.channels[j].position_columns {
            plain.iter_mut().for_each(|row| row[c] *= bone);
        }
    }
    let plain_pos = positions_of(skeleton, &plain);

    // Contacts on the source; plant points from the naive motion.
    let mut contacts: Vec<(usize, usize, usize, Vector3<f64>)> = Vec::new();
    for (fi, &fp) in foot_points.iter().enumerate() {
        let idx = tree.point_index(fp);
        let track: Vec<Point3<f64>> = src_pos.iter().map(|ps| ps[idx]).collect();
        for (s, e) in detect_contacts(&track, dt, src_leg, &options.contact) {
            let mut mean = Vector3::zeros();
            for ps in &naive_pos[s..e] {
                mean += ps[idx].coords;
            }
            mean /= (e - s) as f64;
            // Not below the floor (the floor constraint holds points half a tolerance above it).
            mean.y = mean.y.max(floor + options.tolerance * tgt_leg);
            contacts.push((fi, s, e, mean));
        }
    }
    // Two points of one leg planted at once (ankle and toe) must get plant points the foot can hold
    // together. Contacts are taken in order of their start; each one that overlaps an earlier contact
    // of another point of the same chain (at most one can, as one point's contacts do not overlap) has
    // its plant moved along the line between the two plants to the distance the two points keep in the
    // starting motion over the overlap (exact for a toe that is the ankle's child). Every overlapping
    // pair is then consistent, also when the heel lifts and lands again under one toe contact.
    let mut order: Vec<usize> = (0..contacts.len()).collect();
    order.sort_by_key(|&i| (contacts[i].1, i));
    for (oi, &ci) in order.iter().enumerate() {
        let (fi, s, e, plant) = contacts[ci];
        let joint = foot_points[fi].joint;
        let earlier = order[..oi].iter().copied().find(|&di| {
            let (fd, sd, ed, _) = contacts[di];
            let jd = foot_points[fd].joint;
            jd != joint && (tree.anc[joint][jd] || tree.anc[jd][joint]) && sd <= s && s < ed
        });
        let Some(di) = earlier else { continue };
        let (fd, _, ed, pd) = contacts[di];
        let (os, oe) = (s, e.min(ed));
        let (ia, ip) = (tree.point_index(foot_points[fd]), tree.point_index(foot_points[fi]));
        let len = naive_pos[os..oe].iter().map(|p| (p[ip] - p[ia]).norm()).sum::<f64>() / (oe - os) as f64;
        let dir = plant - pd;
        if dir.norm() > 1e-12 {
            contacts[ci].3 = pd + dir * (len / dir.norm());
        }
    }
    progress(&format!(
        "{} foot points, {} contacts, leg ratio {ratio:.4}, floor {floor:.4}",
        foot_points.len(),
        contacts.len()
    ));

    let mut equalities = Vec::new();
    for &(fi, s, e, plant) in &contacts {
        for t in s..e {
            equalities.push(Equality { frame: t, point: foot_points[fi], target: plant });
        }
    }
    for h in &options.hands {
        equalities.push(Equality {
            frame: h.frame,
            point: BodyPoint { joint: h.joint, end_site: false },
            target: Vector3::from(h.position),
        });
    }
    let tol = options.tolerance * tgt_leg;
    let problem = Problem {
        skel: skeleton,
        tree: Tree::new(skeleton),
        equalities,
        // Body points only: a frozen joint above the pelvis (a static world-origin root) is no part of the body.
        floor_points: all_points.iter().copied().filter(|p| p.end_site || !frozen[p.joint]).collect(),
        // Held a little above the floor so the result is at or above it after rounding to 6 decimals.
        floor: floor + 0.5 * tol,
        frozen: frozen.clone(),
        position_dof_joints: chain,
        scale: tgt_leg,
        tol: 0.5 * tol,
    };

    let levels = solve_hierarchy(&problem, &mut rows, ((options.coarse_knot_s / dt).round() as usize).max(1), progress);

    // Report.
    let out_pos = positions_of(skeleton, &rows);
    let mut reports = Vec::new();
    for &(fi, s, e, plant) in &contacts {
        let idx = tree.point_index(foot_points[fi]);
        let dist =
            |ps: &[Vec<Point3<f64>>]| ps[s..e].iter().map(|p| (p[idx].coords - plant).norm()).fold(0.0, f64::max);
        // Largest distance from the point's own mean over the contact.
        let own_slide = |ps: &[Vec<Point3<f64>>]| {
            let mean = ps[s..e].iter().map(|p| p[idx].coords).sum::<Vector3<f64>>() / (e - s) as f64;
            ps[s..e].iter().map(|p| (p[idx].coords - mean).norm()).fold(0.0, f64::max)
        };
        let source_slide = own_slide(&src_pos);
        reports.push(ContactReport {
            point: point_name(source, foot_points[fi]),
            foot: fi,
            start: s,
            end: e,
            plant: [plant.x, plant.y, plant.z],
            slide: dist(&out_pos),
            naive_slide: own_slide(&plain_pos),
            source_slide,
        });
    }
    let penetration = |ps: &[Vec<Point3<f64>>]| {
        ps.iter()
            .flat_map(|p| problem.floor_points.iter().map(|&q| floor - p[tree.point_index(q)].y))
            .fold(0.0, f64::max)
    };
    let hand_errors =
        options.hands.iter().map(|h| (out_pos[h.frame][h.joint].coords - Vector3::from(h.position)).norm()).collect();
    let (mut rot_sq, mut rot_n, mut rot_max) = (0.0, 0usize, 0.0f64);
    let (mut root_sq, mut root_n, mut root_max) = (0.0, 0usize, 0.0f64);
    for (j, ch) in tree.channels.iter().enumerate() {
        for &c in &ch.rotation_columns {
            for (r, s) in rows.iter().zip(&source.frames) {
                let d = r[c] - s[c];
                rot_sq += d * d;
                rot_n += 1;
                rot_max = rot_max.max(d.abs());
            }
        }
        if problem.position_dof_joints[j] {
            for &c in &ch.position_columns {
                for (r, s) in rows.iter().zip(&naive) {
                    let d = r[c] - s[c];
                    root_sq += d * d;
                    root_n += 1;
                    root_max = root_max.max(d.abs());
                }
            }
        }
    }
    let rms = |sq: f64, n: usize| if n > 0 { (sq / n as f64).sqrt() } else { 0.0 };
    let (max_violation, _) = problem.violation(&rows);
    let report = RetargetReport {
        feet: foot_points.iter().map(|&p| point_name(source, p)).collect(),
        source_leg_length: src_leg,
        target_leg_length: tgt_leg,
        leg_ratio: ratio,
        floor,
        max_slide: reports.iter().map(|c| c.slide).fold(0.0, f64::max),
        naive_max_slide: reports.iter().map(|c| c.naive_slide).fold(0.0, f64::max),
        contacts: reports,
        max_penetration: penetration(&out_pos),
        naive_max_penetration: penetration(&plain_pos),
        hand_errors,
        rms_rotation_change_deg: rms(rot_sq, rot_n),
        max_rotation_change_deg: rot_max,
        rms_root_change: rms(root_sq, root_n),
        max_root_change: root_max,
        max_violation,
        levels,
    };
    let out = Bvh { joints: skeleton.joints.clone(), frame_time_s: source.frame_time_s, frames: rows };
    Ok((out, report))
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    use crate::formats::reference_bvh as reference;

    #[test]
    fn jacobians_match_central_differences() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(3);
        for name in ["cmu_131_01.bvh", "bandai1_walk_normal_001.bvh", "biovision_example.bvh"] {
            let Some(bvh) = reference(name) else { return };
            let tree = Tree::new(&bvh);
            let points = tree.all_points();
            let dofs: Vec<Dof> = tree
                .channels
                .iter()
                .enumerate()
                .flat_map(|(j, ch)| {
                    let r = ch.rotation_columns.iter().enumerate().map(move |(k, &c)| Dof {
                        joint: j,
                        column: c,
                        kind: DofKind::Rot(k),
                    });
                    let p = ch.position_columns.iter().zip(&ch.position_axes).map(move |(&c, &a)| Dof {
                        joint: j,
                        column: c,
                        kind: DofKind::Pos(a),
                    });
                    r.chain(p).collect::<Vec<_>>()
                })
                .collect();
            let mut worst: f64 = 0.0;
            for _ in 0..3 {
                let f = rng.gen_range(0..bvh.frames.len());
                let row = bvh.frames[f].clone();
                let world = world_transforms(&bvh, &row);
                let pos = world_positions(&bvh, &row);
                let df = dof_frames(&tree, &row, &world, &dofs);
                for &p in &points {
                    let pi = tree.point_index(p);
                    let jac = point_jacobian(&tree, &df, &dofs, p, &pos[pi].coords);
                    for (d, dof) in dofs.iter().enumerate() {
                        // 1e-4 degree / unit steps: central differences err by O(h^2) ~ 1e-8 of the
                        // point's lever arm, far below the 1e-6 relative tolerance below.
                        let h = 1e-4;
                        let mut a = row.clone();
                        a[dof.column] += h;
                        let mut b = row.clone();
                        b[dof.column] -= h;
                        let num =
                            (world_positions(&bvh, &a)[pi].coords - world_positions(&bvh, &b)[pi].coords) / (2.0 * h);
                        let scale = 1.0 + num.norm().max(jac[d].norm());
                        worst = worst.max((num - jac[d]).norm() / scale);
                    }
                }
            }
            println!(
                "{name}: largest relative Jacobian error {worst:.2e} over {} dofs x {} points",
                dofs.len(),
                points.len()
            );
            assert!(worst < 1e-6, "{name}: {worst}");
        }
    }

    /// A foot on a synthetic gait: stance (still on the floor, 0.5 mm noise) for 60% of each 1 s cycle,
    /// swing (forward 0.7 m on a half-cosine, lifted to 10% of the leg on a half-sine) for 40%.
    fn synthetic_gait(frames: usize, dt: f64, leg: f64, seed: u64) -> (Vec<Point3<f64>>, Vec<(usize, usize)>) {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let cycle = (1.0 / dt).round() as usize;
        let stance = cycle * 6 / 10;
        let mut track = Vec::new();
        let mut truth = Vec::new();
        for t in 0..frames {
            let (k, phase) = (t / cycle, t % cycle);
            let (x, y) = if phase < stance {
                (0.7 * k as f64, 0.0)
            } else {
                let u = (phase - stance) as f64 / (cycle - stance) as f64;
                (
                    0.7 * (k as f64 + (1.0 - (std::f64::consts::PI * u).cos()) / 2.0),
                    0.1 * leg * (std::f64::consts::PI * u).sin(),
                )
            };
            let noise = |rng: &mut rand_pcg::Pcg64| rng.gen_range(-0.0005..0.0005);
            track.push(Point3::new(x + noise(&mut rng), 0.05 + y + noise(&mut rng), 0.2 + noise(&mut rng)));
            if phase == 0 {
                truth.push((t, (t + stance).min(frames)));
            }
        }
        (track, truth)
    }

    #[test]
    fn contacts_of_a_synthetic_gait() {
        let (dt, leg) = (1.0 / 120.0, 0.9);
        for seed in 0..5 {
            let (track, truth) = synthetic_gait(600, dt, leg, seed);
            let found = detect_contacts(&track, dt, leg, &ContactParams::default());
            println!("seed {seed}: truth {truth:?}\n        found {found:?}");
            assert_eq!(found.len(), truth.len(), "one contact per stance, none split by the noise");
            for (&(s, e), &(ts, te)) in found.iter().zip(&truth) {
                // The swing starts and ends at zero speed (half-cosine), so the foot is below the enter
                // thresholds a couple of frames before landing and after lifting: at most 4 frames (33 ms)
                // early at the start and late at the end, never inside out.
                assert!(s <= ts + 1 && ts <= s + 4, "start {s} vs {ts}");
                assert!(e + 1 >= te && e <= te + 4, "end {e} vs {te}");
            }
        }
        // A foot that never stops is never in contact; a stop shorter than the minimum duration is dropped.
        let moving: Vec<Point3<f64>> = (0..300).map(|t| Point3::new(t as f64 * 0.01, 0.0, 0.0)).collect();
        assert!(detect_contacts(&moving, dt, leg, &ContactParams::default()).is_empty());
        let mut short = moving.clone();
        for p in short.iter_mut().skip(100).take(8) {
            *p = Point3::new(1.0, 0.0, 0.0);
        }
        assert!(detect_contacts(&short, dt, leg, &ContactParams::default()).is_empty(), "8 frames < 0.1 s");
        assert!(detect_contacts(&[], dt, leg, &ContactParams::default()).is_empty());
    }

    /// A small two-legged character with one arm, metres, and a smooth random motion.
    fn synthetic_character(frames: usize, seed: u64) -> Bvh {
        let text = "HIERARCHY\nROOT Hips\n{\nOFFSET 0 0 0\nCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation\n\
            JOINT LThigh\n{\nOFFSET 0.1 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\nJOINT LShin\n{\nOFFSET 0 -0.45 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n\
            JOINT LFoot\n{\nOFFSET 0 -0.45 0\nCHANNELS 3 Zrotation Xrotation Yrotation\nEnd Site\n{\nOFFSET 0 -0.05 0.15\n}\n}\n}\n}\n\
            JOINT RThigh\n{\nOFFSET -0.1 0 0\nCHANNELS 3 Zrotation Xrotation Yrotation\nJOINT RShin\n{\nOFFSET 0 -0.45 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n\
            JOINT RFoot\n{\nOFFSET 0 -0.45 0\nCHANNELS 3 Zrotation Xrotation Yrotation\nEnd Site\n{\nOFFSET 0 -0.05 0.15\n}\n}\n}\n}\n\
            JOINT Spine\n{\nOFFSET 0 0.2 0\nCHANNELS 3 Zrotation Xrotation Yrotation\nJOINT LArm\n{\nOFFSET 0.2 0.3 0\nCHANNELS 3 Zrotation Xrotation Yrotation\n\
            JOINT LHand\n{\nOFFSET 0 -0.3 0\nCHANNELS 3 Zrotation Xrotation Yrotation\nEnd Site\n{\nOFFSET 0 -0.1 0\n}\n}\n}\n}\n}\n\
            MOTION\nFrames: 1\nFrame Time: 0.0083333333\n0 0.95 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0 0\n";
        let mut bvh = crate::formats::bvh::read_bvh(text).unwrap();
        let mut rng = rand_pcg::Pcg64::seed_from_u64(seed);
        let width = bvh.channel_count();
        let waves: Vec<[(f64, f64, f64); 3]> = (0..width)
            .map(|_| {
                std::array::from_fn(|_| {
                    (rng.gen_range(-8.0..8.0), rng.gen_range(0.3..2.0), rng.gen_range(0.0..std::f64::consts::TAU))
                })
            })
            .collect();
        let first = bvh.frames[0].clone();
        bvh.frames = (0..frames)
            .map(|t| {
                let time = t as f64 * bvh.frame_time_s;
                (0..width)
                    .map(|c| {
                        let wiggle: f64 =
                            waves[c].iter().map(|(a, f, p)| a * (f * time * std::f64::consts::TAU + p).sin()).sum();
                        match c {
                            0 => 0.0,
                            1 => first[1] + 0.002 * wiggle,
                            2 => time,
                            _ => wiggle,
                        }
                    })
                    .collect()
            })
            .collect();
        bvh
    }

    #[test]
    fn optimiser_meets_synthetic_constraints() {
        let bvh = synthetic_character(240, 7);
        let tree = Tree::new(&bvh);
        let pos = positions_of(&bvh, &bvh.frames);
        let (lfoot, rfoot, hand) =
            (bvh.joint_index("LFoot").unwrap(), bvh.joint_index("RFoot").unwrap(), bvh.joint_index("LHand").unwrap());
        let all = tree.all_points();
        let lowest = pos.iter().flat_map(|p| p.iter().map(|q| q.y)).fold(f64::INFINITY, f64::min);
        // The floor 2 cm above the motion's lowest point: the floor constraint has work to do.
        let floor = lowest + 0.02;
        let mean =
            |j: usize, s: usize, e: usize| pos[s..e].iter().map(|p| p[j].coords).sum::<Vector3<f64>>() / (e - s) as f64;
        let mut equalities = Vec::new();
        let plant = |j: usize, s: usize, e: usize, shift: Vector3<f64>, eqs: &mut Vec<Equality>| {
            let mut target = mean(j, s, e) + shift;
            target.y = target.y.max(floor + 1e-4);
            for t in s..e {
                eqs.push(Equality { frame: t, point: BodyPoint { joint: j, end_site: false }, target });
            }
            target
        };
        plant(lfoot, 30, 100, Vector3::zeros(), &mut equalities);
        plant(rfoot, 120, 200, Vector3::new(0.02, 0.0, 0.03), &mut equalities);
        let hand_target = pos[150][hand].coords + Vector3::new(0.05, 0.05, 0.0);
        equalities.push(Equality {
            frame: 150,
            point: BodyPoint { joint: hand, end_site: false },
            target: hand_target,
        });
        let leg = 0.9;
        // The tolerance the retargeter uses by default: 1e-5 leg lengths (9 micrometres here).
        let tol = 1e-5 * leg;
        let problem = Problem {
            skel: &bvh,
            tree: Tree::new(&bvh),
            equalities: equalities.clone(),
            floor_points: all.clone(),
            floor,
            frozen: vec![false; bvh.joints.len()],
            position_dof_joints: (0..bvh.joints.len()).map(|j| j == 0).collect(),
            scale: leg,
            tol,
        };
        let before = problem.violation(&bvh.frames).0;
        let mut rows = bvh.frames.clone();
        let levels = solve_hierarchy(&problem, &mut rows, 24, &mut |l| println!("{l}"));
        let after = positions_of(&bvh, &rows);
        let worst_eq = equalities
            .iter()
            .map(|e| (after[e.frame][tree.point_index(e.point)].coords - e.target).norm())
            .fold(0.0, f64::max);
        let lowest_after =
            after.iter().flat_map(|p| all.iter().map(|&q| p[tree.point_index(q)].y)).fold(f64::INFINITY, f64::min);
        let change: f64 = rows
            .iter()
            .zip(&bvh.frames)
            .flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs()))
            .fold(0.0, f64::max);
        println!(
            "violation {before:.4} -> {worst_eq:.2e} (tol {tol:.1e}); lowest point {:.2e} above the floor; largest channel change {change:.3}; {} levels",
            lowest_after - floor,
            levels.len()
        );
        assert!(before > 0.01, "the constraints start violated by centimetres");
        assert!(worst_eq <= tol, "equalities met to the tolerance: {worst_eq}");
        assert!(lowest_after >= floor - tol, "nothing below the floor: {}", lowest_after - floor);
        // Small constraint changes need small channel changes: a few degrees, not a different motion.
        assert!(change < 20.0, "largest channel change {change}");
        // For the record: the floor raised by 2 cm moves every frame, so no frame is left unchanged.
        let early: f64 = rows[..10]
            .iter()
            .zip(&bvh.frames[..10])
            .flat_map(|(a, b)| a.iter().zip(b).skip(3).map(|(x, y)| (x - y).abs()))
            .fold(0.0, f64::max);
        println!("largest rotation change in frames 0..10: {early:.4} deg");
    }
}
