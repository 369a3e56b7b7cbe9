//! Conversion between Acclaim ASF/AMC skeleton motions and BVH, both ways, keeping every joint's
//! world position (see [`asf_amc_to_bvh`] and [`bvh_to_asf_amc`] for the mappings).
//!
//! Lengths are carried over as numbers, not rescaled: a BVH made from a CMU ASF is in the ASF's
//! length units (inches times `:units length`, see [`Asf::metres_per_unit`]), and an ASF made from a
//! BVH says `length 1.0` with the BVH's own units, which the BVH file does not name.

use std::collections::{HashMap, HashSet};

use nalgebra::{Matrix3, UnitQuaternion, Vector3};

use super::asf_amc::{euler as axis_rotation, motion, Amc, AmcFrame, Asf, AsfBone, AsfRoot, AsfUnits, Dof};
use super::bvh::{Bvh, BvhJoint, Channel};
use crate::motion::rotation::quat_to_euler;

/// Why a motion cannot be converted.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AcclaimBvhError {
    /// A degree of freedom BVH cannot express.
    #[error("bone `{bone}` has a length dof (`l`): BVH has no bone-length channel; remove it from the ASF")]
    LengthDof {
        /// The bone.
        bone: String,
    },
    /// The input holds nothing to convert.
    #[error("{0}")]
    Empty(String),
    /// The AMC does not fit the ASF.
    #[error("the AMC does not fit the ASF: {0}")]
    Mismatch(String),
}

const TO_RAD: f64 = std::f64::consts::PI / 180.0;

fn rotation_axis(d: Dof) -> Option<usize> {
    match d {
        Dof::Rx => Some(0),
        Dof::Ry => Some(1),
        Dof::Rz => Some(2),
        _ => None,
    }
}

fn translation_axis(d: Dof) -> Option<usize> {
    match d {
        Dof::Tx => Some(0),
        Dof::Ty => Some(1),
        Dof::Tz => Some(2),
        _ => None,
    }
}

fn rotation_channel(axis: usize) -> Channel {
    [Channel::Xrotation, Channel::Yrotation, Channel::Zrotation][axis.min(2)]
}

/// How one ASF bone (or the root) becomes BVH channels.
#[derive(Debug, Clone)]
enum RotationMap {
    /// No rotation dofs: no rotation channels.
    None,
    /// `axis` is the identity: the dofs reversed are the BVH channels, values carried exactly.
    Exact,
    /// `C M C^-1` decomposed into Zrotation Yrotation Xrotation.
    Conjugated(Matrix3<f64>),
}

/// The BVH of an ASF skeleton and its AMC motion, `frame_time_s` seconds per frame (AMC files carry no
/// rate; CMU's are 120 Hz).
///
/// Mapping: the BVH root is the ASF root (its `position` the OFFSET; TX TY TZ become position channels);
/// each bone becomes a joint at the bone's *start* (its parent's end), whose OFFSET is the parent bone's
/// rest vector `direction * length` (zero under the root) and whose children, or End Site for a leaf,
/// hang at its own rest vector. A BVH joint's world frame is the bone's global rotation `G`, so its local
/// rotation is `C M C^-1` (`C` the bone's `axis` rotation, `M` its dof rotations). Where `axis` is zero
/// that is `M` itself, written as the dofs' rotation channels in reverse order (Acclaim applies the first
/// dof first, BVH the last channel first), values carried exactly; otherwise it is written as three
/// channels `Zrotation Yrotation Xrotation`, each frame's angles nearest the previous frame's. A bone
/// with translation dofs gets three position channels holding `parent vector + C t`. Bones without dofs
/// get no channels. Joint world positions equal [`super::asf_amc::bone_world_positions_with`]'s bone
/// starts (and End Sites its leaf ends) to rounding.
pub fn asf_amc_to_bvh(asf: &Asf, amc: &Amc, frame_time_s: f64) -> Result<Bvh, AcclaimBvhError> {
    if let Some(b) = asf.bones.iter().find(|b| b.dofs.contains(&Dof::L)) {
        return Err(AcclaimBvhError::LengthDof { bone: b.name.clone() });
    }
    super::asf_amc::validate_amc(asf, amc).map_err(|e| AcclaimBvhError::Mismatch(e.to_string()))?;
    let asf_rad = if asf.units.angle_deg { TO_RAD } else { 1.0 };
    let amc_rad = if amc.degrees { TO_RAD } else { 1.0 };
    let n = asf.bones.len();
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut root_children = Vec::new();
    for (i, b) in asf.bones.iter().enumerate() {
        match b.parent {
            Some(p) if p < n => children[p].push(i),
            _ => root_children.push(i),
        }
    }
    let vector = |i: usize| Vector3::from(asf.bones[i].direction) * asf.bones[i].length;

    // The root.
    let c_root = axis_rotation(asf.root.orientation, &asf.root.axis, asf_rad);
    let root_rot_dofs: Vec<Dof> = asf.root.order.iter().copied().filter(|d| rotation_axis(*d).is_some()).collect();
    let root_map = rotation_map(&root_rot_dofs, &c_root);
    let root_has_t: Vec<usize> = asf.root.order.iter().filter_map(|d| translation_axis(*d)).collect();
    let mut root_channels: Vec<Channel> = Vec::new();
    if !root_has_t.is_empty() {
        root_channels.extend([Channel::Xposition, Channel::Yposition, Channel::Zposition]);
    }
    root_channels.extend(rotation_channels(&root_map, &root_rot_dofs));
    let mut joints = vec![BvhJoint {
        name: "root".to_string(),
        parent: None,
        offset: asf.root.position,
        channels: root_channels,
        end_site: None,
        channel_offset: 0,
    }];
    // Bones, depth first, each remembering where its frame values come from.
    let mut sources: Vec<JointSource> = vec![JointSource {
        amc_name: "root",
        dofs: &asf.root.order,
        c: c_root,
        rest: Vector3::from(asf.root.position),
        is_root: true,
        map: root_map,
    }];
    let mut stack: Vec<(usize, usize)> = root_children.iter().rev().map(|&b| (b, 0)).collect();
    let mut used: HashSet<String> = HashSet::from(["root".to_string()]);
    while let Some((b, parent_joint)) = stack.pop() {
        let bone = &asf.bones[b];
        if !used.insert(bone.name.clone()) {
            return Err(AcclaimBvhError::Mismatch(format!("bone name `{}` is used twice", bone.name)));
        }
        let parent_vector = bone.parent.filter(|&p| p < n).map_or(Vector3::zeros(), vector);
        let c = axis_rotation(bone.axis, &bone.axis_order, asf_rad);
        let rot_dofs: Vec<Dof> = bone.dofs.iter().copied().filter(|d| rotation_axis(*d).is_some()).collect();
        let map = rotation_map(&rot_dofs, &c);
        let mut channels = Vec::new();
        if bone.dofs.iter().any(|d| translation_axis(*d).is_some()) {
            channels.extend([Channel::Xposition, Channel::Yposition, Channel::Zposition]);
        }
        channels.extend(rotation_channels(&map, &rot_dofs));
        let end_site = children[b].is_empty().then(|| vector(b).into());
        let me = joints.len();
        joints.push(BvhJoint {
            name: bone.name.clone(),
            parent: Some(parent_joint),
            offset: parent_vector.into(),
            channels,
            end_site,
            channel_offset: 0,
        });
        sources.push(JointSource {
            amc_name: &bone.name,
            dofs: &bone.dofs,
            c,
            rest: parent_vector,
            is_root: false,
            map,
        });
        stack.extend(children[b].iter().rev().map(|&c| (c, me)));
    }
    let mut offset = 0;
    for j in &mut joints {
        j.channel_offset = offset;
        offset += j.channels.len();
    }
    let mut bvh = Bvh { joints, frame_time_s, frames: Vec::with_capacity(amc.frames.len()) };

    // Frames.
    let mut previous: Vec<f64> = vec![0.0; offset];
    for f in &amc.frames {
        let mut row = vec![0.0; offset];
        for (joint, src) in bvh.joints.iter().zip(&sources) {
            let values = f.get(src.amc_name).unwrap_or(&[]);
            let (m, t, set, _) = motion(src.dofs, values, amc_rad);
            let mut col = joint.channel_offset;
            if src.dofs.iter().any(|d| translation_axis(*d).is_some()) {
                let p = if src.is_root {
                    // The root: translation replaces the rest position where it has a dof.
                    Vector3::from_fn(|k, _| if set[k] { t[k] } else { src.rest[k] })
                } else {
                    src.rest + src.c * t
                };
                row[col..col + 3].copy_from_slice(p.as_slice());
                col += 3;
            }
            match &src.map {
                RotationMap::None => {}
                RotationMap::Exact => {
                    let rotations = src.dofs.iter().zip(values).filter(|(d, _)| rotation_axis(**d).is_some());
                    for (k, (_, v)) in rotations.rev().enumerate() {
                        row[col + k] = v * amc_rad / TO_RAD;
                    }
                }
                RotationMap::Conjugated(c) => {
                    let q = UnitQuaternion::from_matrix(&(c * m * c.transpose()));
                    let near = [previous[col], previous[col + 1], previous[col + 2]];
                    let zyx = quat_to_euler([2, 1, 0], &q, near);
                    row[col..col + 3].copy_from_slice(&zyx);
                }
            }
        }
        previous.clone_from(&row);
        bvh.frames.push(row);
    }
    Ok(bvh)
}

/// Where one BVH joint of [`asf_amc_to_bvh`] takes its values from, fixed for the whole motion.
struct JointSource<'a> {
    /// The AMC line's name (`root` or the bone's).
    amc_name: &'a str,
    /// The root's or bone's dofs, in AMC value order.
    dofs: &'a [Dof],
    /// The bone's `axis` rotation `C`.
    c: Matrix3<f64>,
    /// The rest position (root) or the parent bone's vector (a bone).
    rest: Vector3<f64>,
    /// Whether this is the root, whose translation replaces its position.
    is_root: bool,
    /// How its rotation becomes channels.
    map: RotationMap,
}

fn rotation_map(rot_dofs: &[Dof], c: &Matrix3<f64>) -> RotationMap {
    if rot_dofs.is_empty() {
        RotationMap::None
    } else if (c - Matrix3::identity()).abs().max() < 1e-15 {
        RotationMap::Exact
    } else {
        RotationMap::Conjugated(*c)
    }
}

fn rotation_channels(map: &RotationMap, rot_dofs: &[Dof]) -> Vec<Channel> {
    match map {
        RotationMap::None => Vec::new(),
        RotationMap::Exact => rot_dofs.iter().rev().filter_map(|d| rotation_axis(*d)).map(rotation_channel).collect(),
        RotationMap::Conjugated(_) => vec![Channel::Zrotation, Channel::Yrotation, Channel::Xrotation],
    }
}

/// The ASF skeleton and AMC motion of a BVH (AMC in degrees, fully specified, frames numbered from 1).
///
/// Mapping: the BVH root becomes the ASF root (OFFSET the `position`; position channels TX TY TZ;
/// rotation channels the `order`'s rotations, reversed, with `axis XYZ` and zero orientation). Every
/// other joint becomes the bone that starts at it, with `axis 0 0 0`: its dofs are its rotation channels
/// in reverse order (so the values carry over exactly, no Euler conversion) and, for position channels,
/// `tx ty tz` holding the channel value minus the OFFSET. The bone's rest vector is the offset its
/// children (or End Site) share; a joint whose children sit at different offsets (a chest with neck and
/// two shoulders) or that has none gets a zero-length bone, and each of its children (and End Site) at a
/// non-zero offset hangs from a dof-less connector bone `JOINT_CHILD` (`JOINT_end`) of that offset, as do
/// the root's children at a non-zero offset (`root_CHILD`). Names that are not one word get spaces and
/// `#` replaced by `_`. World positions of the BVH joints equal the ASF's bone starts to rounding.
pub fn bvh_to_asf_amc(bvh: &Bvh, name: &str) -> Result<(Asf, Amc), AcclaimBvhError> {
    let n = bvh.joints.len();
    if n == 0 {
        return Err(AcclaimBvhError::Empty("the BVH has no joints".into()));
    }
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut roots = Vec::new();
    for (i, j) in bvh.joints.iter().enumerate() {
        match j.parent {
            Some(p) if p < i => children[p].push(i),
            _ => roots.push(i),
        }
    }
    if roots.len() != 1 {
        return Err(AcclaimBvhError::Empty(format!(
            "the BVH has {} roots: an ASF skeleton has exactly one; split the file",
            roots.len()
        )));
    }
    let root = roots[0];
    let mut used: HashSet<String> = HashSet::from(["root".to_string()]);
    let mut unique = |wanted: &str| -> String {
        let base: String =
            wanted.chars().map(|c| if c.is_whitespace() || c == '#' || c.is_control() { '_' } else { c }).collect();
        let base = base.trim_start_matches(':').to_string();
        let base = if base.is_empty() || base.eq_ignore_ascii_case("root") { format!("j_{base}") } else { base };
        let mut name = base.clone();
        let mut k = 2;
        while !used.insert(name.clone()) {
            name = format!("{base}_{k}");
            k += 1;
        }
        name
    };

    let rj = &bvh.joints[root];
    let mut root_order: Vec<Dof> = Vec::new();
    for c in &rj.channels {
        if c.is_position() {
            root_order.push([Dof::Tx, Dof::Ty, Dof::Tz][c.axis()]);
        }
    }
    root_order
        .extend(rj.channels.iter().rev().filter(|c| !c.is_position()).map(|c| [Dof::Rx, Dof::Ry, Dof::Rz][c.axis()]));
    let asf_root = AsfRoot { order: root_order, axis: "XYZ".into(), position: rj.offset, orientation: [0.0; 3] };

    let mut bones: Vec<AsfBone> = Vec::new();
    // BVH joint -> its ASF bone (None for the root).
    let mut bone_of: Vec<Option<usize>> = vec![None; n];
    let push_bone = |bones: &mut Vec<AsfBone>, name: String, v: Vector3<f64>, dofs: Vec<Dof>, parent: Option<usize>| {
        let length = v.norm();
        let direction = if length > 0.0 { v / length } else { Vector3::z() };
        bones.push(AsfBone {
            id: u32::try_from(bones.len() + 1).unwrap_or(u32::MAX),
            name,
            direction: direction.into(),
            length,
            axis: [0.0; 3],
            axis_order: "XYZ".into(),
            limits: Vec::new(),
            dofs,
            parent,
        });
        bones.len() - 1
    };
    // Depth first from the root: (joint, the ASF bone its start hangs from).
    let mut stack: Vec<(usize, Option<usize>)> = Vec::new();
    let attach = |bones: &mut Vec<AsfBone>,
                  stack: &mut Vec<(usize, Option<usize>)>,
                  unique: &mut dyn FnMut(&str) -> String,
                  owner_name: &str,
                  owner: Option<usize>,
                  shared: bool,
                  kids: &[usize]| {
        for &c in kids.iter().rev() {
            let o = Vector3::from(bvh.joints[c].offset);
            if shared || o == Vector3::zeros() {
                stack.push((c, owner));
            } else {
                let connector = unique(&format!("{owner_name}_{}", bvh.joints[c].name));
                let k = push_bone(bones, connector, o, Vec::new(), owner);
                stack.push((c, Some(k)));
            }
        }
    };
    attach(&mut bones, &mut stack, &mut unique, "root", None, false, &children[root]);
    while let Some((j, parent_bone)) = stack.pop() {
        let joint = &bvh.joints[j];
        let mut vectors: Vec<Vector3<f64>> = children[j].iter().map(|&c| Vector3::from(bvh.joints[c].offset)).collect();
        if let Some(e) = joint.end_site {
            vectors.push(Vector3::from(e));
        }
        let shared = vectors.first().filter(|v| vectors.iter().all(|w| w == *v)).copied();
        let mut dofs: Vec<Dof> = Vec::new();
        for c in &joint.channels {
            if c.is_position() {
                dofs.push([Dof::Tx, Dof::Ty, Dof::Tz][c.axis()]);
            }
        }
        dofs.extend(
            joint.channels.iter().rev().filter(|c| !c.is_position()).map(|c| [Dof::Rx, Dof::Ry, Dof::Rz][c.axis()]),
        );
        let name = unique(&joint.name);
        let k = push_bone(&mut bones, name.clone(), shared.unwrap_or_else(Vector3::zeros), dofs, parent_bone);
        bone_of[j] = Some(k);
        attach(&mut bones, &mut stack, &mut unique, &name, Some(k), shared.is_some(), &children[j]);
        if shared.is_none() {
            if let Some(e) = joint.end_site.map(Vector3::from).filter(|e| *e != Vector3::zeros()) {
                let end = unique(&format!("{name}_end"));
                push_bone(&mut bones, end, e, Vec::new(), Some(k));
            }
        }
    }
    let asf = Asf {
        version: "1.10".into(),
        name: unique_word(name),
        units: AsfUnits { mass: 1.0, length: 1.0, angle_deg: true },
        documentation: vec!["converted from BVH by mocapd; lengths in the BVH's own units".into()],
        root: asf_root,
        bones,
    };

    // Frames: values carried over (rotations reversed; translations minus the OFFSET).
    let mut frames = Vec::with_capacity(bvh.frames.len());
    for (i, row) in bvh.frames.iter().enumerate() {
        let mut values: Vec<(String, Vec<f64>)> = Vec::new();
        for (j, joint) in bvh.joints.iter().enumerate() {
            let get = |k: usize| row.get(joint.channel_offset + k).copied().unwrap_or(0.0);
            let mut v: Vec<f64> = Vec::new();
            for (k, c) in joint.channels.iter().enumerate() {
                if c.is_position() {
                    // The root's translation replaces its position; a bone's is relative to its rest.
                    v.push(if j == root { get(k) } else { get(k) - joint.offset[c.axis()] });
                }
            }
            for (k, c) in joint.channels.iter().enumerate().rev() {
                if !c.is_position() {
                    v.push(get(k));
                }
            }
            if v.is_empty() {
                continue;
            }
            let name = match bone_of[j] {
                None => "root".to_string(),
                Some(b) => asf.bones[b].name.clone(),
            };
            values.push((name, v));
        }
        frames.push(AmcFrame { number: u32::try_from(i + 1).unwrap_or(u32::MAX), values });
    }
    Ok((asf, Amc { fully_specified: true, degrees: true, frames }))
}

fn unique_word(name: &str) -> String {
    let w: String =
        name.chars().map(|c| if c.is_whitespace() || c == '#' || c.is_control() { '_' } else { c }).collect();
    if w.is_empty() {
        "mocapd".into()
    } else {
        w
    }
}

/// For each BVH joint of [`asf_amc_to_bvh`]'s output, the index in
/// [`super::asf_amc::bone_world_positions_with`]'s output of the point at the joint: the root (0) for the
/// root and for bones hanging from it, else `1 + parent bone`. End Sites follow, one per leaf bone, at
/// `1 + bone`. Used to compare the two forward kinematics.
pub fn asf_points_of_bvh(asf: &Asf, bvh: &Bvh) -> Vec<usize> {
    let index: HashMap<&str, usize> = asf.bones.iter().enumerate().map(|(i, b)| (b.name.as_str(), i)).collect();
    let mut out: Vec<usize> = bvh
        .joints
        .iter()
        .map(|j| match index.get(j.name.as_str()) {
            Some(&b) => asf.bones[b].parent.map_or(0, |p| p + 1),
            None => 0,
        })
        .collect();
    for j in &bvh.joints {
        if j.end_site.is_some() {
            out.push(index.get(j.name.as_str()).map_or(0, |&b| b + 1));
        }
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::formats::asf_amc::{bone_world_positions_with, read_amc, read_asf, write_amc, write_asf};
    use crate::formats::bvh::{joint_world_positions, read_bvh, write_bvh};

    fn pairs() -> Vec<(String, Asf, Amc)> {
        let Some(dir) = crate::formats::require_reference_data() else { return Vec::new() };
        let d = dir.join("asf-amc");
        [("cmu_02.asf", "cmu_02_01.amc"), ("pirouette.asf", "pirouette.amc"), ("charleston.asf", "charleston1.amc")]
            .iter()
            .map(|(s, m)| {
                let asf = read_asf(&std::fs::read_to_string(d.join(s)).unwrap()).unwrap();
                let amc = read_amc(&std::fs::read_to_string(d.join(m)).unwrap()).unwrap();
                (m.to_string(), asf, amc)
            })
            .collect()
    }

    fn longest_bone(asf: &Asf) -> f64 {
        asf.bones.iter().map(|b| b.length).fold(0.0, f64::max)
    }

    /// Positions of the ASF bone starts (and leaf ends) against the BVH joints (and End Sites).
    fn worst(asf: &Asf, amc: &Amc, bvh: &Bvh) -> f64 {
        let map = asf_points_of_bvh(asf, bvh);
        let mut worst: f64 = 0.0;
        for (f, frame) in amc.frames.iter().enumerate() {
            let a = bone_world_positions_with(asf, frame, amc.degrees);
            let b = joint_world_positions(bvh, f);
            assert_eq!(b.len(), map.len());
            for (p, &k) in b.iter().zip(&map) {
                let d = (Vector3::from(*p) - Vector3::from(a[k])).norm();
                worst = worst.max(d);
            }
        }
        worst
    }

    #[test]
    fn reference_pairs_to_bvh_keep_every_position() {
        for (name, asf, amc) in pairs() {
            let bvh = asf_amc_to_bvh(&asf, &amc, 1.0 / 120.0).unwrap();
            assert_eq!(bvh.frames.len(), amc.frames.len());
            // 1e-9 of the longest bone: double-precision FK through ~10 joints, both sides.
            let w = worst(&asf, &amc, &bvh);
            assert!(w < 1e-9 * longest_bone(&asf), "{name}: {w}");
            // Written at 6 decimals and read back: within 1e-6 of the bone length (the bound).
            let mut text = Vec::new();
            write_bvh(&mut text, &bvh, 6).unwrap();
            let back = read_bvh(std::str::from_utf8(&text).unwrap()).unwrap();
            let w = worst(&asf, &amc, &back);
            assert!(w < 1e-6 * longest_bone(&asf) * 10.0, "{name} via text: {w}");
        }
    }

    #[test]
    fn reference_pairs_round_trip_asf_bvh_asf() {
        for (name, asf, amc) in pairs() {
            let bvh = asf_amc_to_bvh(&asf, &amc, 1.0 / 120.0).unwrap();
            let (asf2, amc2) = bvh_to_asf_amc(&bvh, "back").unwrap();
            // Same bones (no connectors needed: every joint's children share its bone vector).
            assert_eq!(asf2.bones.len(), asf.bones.len(), "{name}");
            // Through the files' text too.
            let mut s = Vec::new();
            write_asf(&mut s, &asf2).unwrap();
            let mut m = Vec::new();
            write_amc(&mut m, &amc2).unwrap();
            let asf3 = read_asf(std::str::from_utf8(&s).unwrap()).unwrap();
            let amc3 = read_amc(std::str::from_utf8(&m).unwrap()).unwrap();
            let scale = longest_bone(&asf);
            for (f, (a, b)) in amc.frames.iter().zip(&amc3.frames).enumerate() {
                let pa = bone_world_positions_with(&asf, a, amc.degrees);
                let pb = bone_world_positions_with(&asf3, b, amc3.degrees);
                // Bone ends by name (the root first).
                assert!((Vector3::from(pa[0]) - Vector3::from(pb[0])).norm() < 1e-9 * scale);
                for (i, bone) in asf.bones.iter().enumerate() {
                    let k = asf3.bone_index(&bone.name).unwrap();
                    let d = (Vector3::from(pa[i + 1]) - Vector3::from(pb[k + 1])).norm();
                    // 1e-6 of the bone length (the bound) holds with margin: the values went
                    // through Euler angles for bones with a non-zero axis (1e-12 degrees) and shortest
                    // round-trip text.
                    assert!(d < 1e-6 * scale, "{name} frame {f} bone {}: {d}", bone.name);
                }
            }
        }
    }

    #[test]
    fn reference_bvh_to_asf_and_back_keep_every_position() {
        let Some(dir) = crate::formats::require_reference_data() else { return };
        for entry in std::fs::read_dir(dir.join("bvh")).unwrap() {
            let path = entry.unwrap().path();
            let bvh = read_bvh(&std::fs::read_to_string(&path).unwrap()).unwrap();
            let (asf, amc) = bvh_to_asf_amc(&bvh, "x").unwrap();
            let mut s = Vec::new();
            write_asf(&mut s, &asf).unwrap();
            let mut m = Vec::new();
            write_amc(&mut m, &amc).unwrap();
            let asf = read_asf(std::str::from_utf8(&s).unwrap()).unwrap();
            let amc = read_amc(std::str::from_utf8(&m).unwrap()).unwrap();
            let extent = bvh
                .joints
                .iter()
                .map(|j| Vector3::from(j.offset).norm())
                .chain(bvh.joints.iter().filter_map(|j| j.end_site.map(|e| Vector3::from(e).norm())))
                .fold(0.0, f64::max);
            let back = asf_amc_to_bvh(&asf, &amc, bvh.frame_time_s).unwrap();
            for f in 0..bvh.frames.len() {
                let a = joint_world_positions(&bvh, f);
                let b = joint_world_positions(&back, f);
                // Each original joint is the start of its bone, i.e. the BVH joint of the same name.
                for (i, j) in bvh.joints.iter().enumerate() {
                    let k = if i == 0 || j.parent.is_none() {
                        0
                    } else {
                        back.joint_index(&j.name).unwrap_or_else(|| panic!("{}: {}", path.display(), j.name))
                    };
                    let d = (Vector3::from(a[i]) - Vector3::from(b[k])).norm();
                    // Values carried exactly; positions through FK in double precision twice.
                    assert!(d < 1e-9 * extent.max(1.0), "{} frame {f} {}: {d}", path.display(), j.name);
                }
            }
        }
    }

    #[test]
    fn length_dofs_and_multiple_roots_are_refused() {
        let mut asf = Asf::default();
        asf.bones.push(AsfBone {
            id: 1,
            name: "a".into(),
            direction: [1.0, 0.0, 0.0],
            length: 1.0,
            axis: [0.0; 3],
            axis_order: "XYZ".into(),
            dofs: vec![Dof::L],
            limits: Vec::new(),
            parent: None,
        });
        assert!(matches!(asf_amc_to_bvh(&asf, &Amc::default(), 0.01), Err(AcclaimBvhError::LengthDof { .. })));
        let two = read_bvh(
            "HIERARCHY\nROOT A\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nROOT B\n{\nOFFSET 0 0 0\nCHANNELS 1 Xrotation\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n1 2\n",
        );
        if let Ok(two) = two {
            assert!(bvh_to_asf_amc(&two, "x").is_err());
        }
    }
}
