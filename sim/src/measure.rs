//! What an operator would measure on the simulated performer with calipers and a tape (Plug-in
//! Gait's subject measurements), from its capsule geometry in the T-pose, in metres, named as
//! `mocap_engine::skeleton::centres::Measurements` expects.
//!
//! - `knee_width`: across the femoral epicondyles = the thigh capsule's diameter (the widest body
//!   part at the knee: the shank capsule is thinner).
//! - `ankle_width`: across the malleoli = the shank capsule's diameter.
//! - `elbow_width`: across the humeral epicondyles = the upper-arm capsule's diameter.
//! - `wrist_width`: across the styloids = the forearm capsule's diameter.
//! - `hand_thickness`: the hand capsule's diameter.
//! - `leg_length`: left ASIS to left medial malleolus (the skin under LASI to the medial surface of
//!   the shank capsule at the ankle joint), T-pose.
//! - `asis_distance`: between the skin points under LASI and RASI.
//! - `marker_diameter`: twice the marker radius; `marker_base`: the skin-to-sphere gap
//!   ([`crate::performer::MARKER_BASE_M`]).

use std::collections::BTreeMap;

use nalgebra::Point3;

use crate::performer::{Performer, WorldCapsule, L_ANKLE, L_KNEE, MARKER_BASE_M};

fn radius(p: &Performer, name: &str) -> f64 {
    p.capsules().iter().find(|c| c.name == name).map_or(0.0, |c| c.radius_m)
}

fn closest_on_axis(c: &WorldCapsule, q: &Point3<f64>) -> Point3<f64> {
    let ab = c.b - c.a;
    let len2 = ab.norm_squared();
    let t = if len2 > 0.0 { ((q - c.a).dot(&ab) / len2).clamp(0.0, 1.0) } else { 0.0 };
    c.a + ab * t
}

/// The skin point under marker `name` in the T-pose (the marker centre moved back by its radius
/// and base along the normal of the capsule it rests on).
fn skin_under(p: &Performer, name: &str) -> Option<Point3<f64>> {
    let pose = p.t_pose();
    let i = p.markers().iter().position(|m| m.name == name)?;
    let m = *p.marker_positions(&pose).get(i)?;
    let caps = p.world_capsules(&pose);
    let c = caps.iter().min_by(|a, b| a.signed_distance(&m).total_cmp(&b.signed_distance(&m)))?;
    let n = (m - closest_on_axis(c, &m)).try_normalize(1e-12)?;
    Some(m - n * (p.marker_radius_m() + MARKER_BASE_M))
}

/// The measurements of `performer` (see the module docs), metres.
pub fn measurements(performer: &Performer) -> BTreeMap<String, f64> {
    let mut out = BTreeMap::new();
    out.insert("knee_width".to_string(), 2.0 * radius(performer, "l_thigh"));
    out.insert("ankle_width".to_string(), 2.0 * radius(performer, "l_shank"));
    out.insert("elbow_width".to_string(), 2.0 * radius(performer, "l_upper_arm"));
    out.insert("wrist_width".to_string(), 2.0 * radius(performer, "l_forearm"));
    out.insert("hand_thickness".to_string(), 2.0 * radius(performer, "l_hand"));
    out.insert("marker_diameter".to_string(), 2.0 * performer.marker_radius_m());
    out.insert("marker_base".to_string(), MARKER_BASE_M);
    let pose = performer.t_pose();
    // Medial malleolus: the medial (-y for the left leg) surface of the shank capsule at the ankle.
    let ankle = pose.joint_position(L_ANKLE);
    let shank_r = radius(performer, "l_shank");
    let medial = pose.world_from_segment[L_KNEE].rotation * nalgebra::Vector3::new(0.0, -shank_r, 0.0);
    let malleolus = ankle + medial;
    if let (Some(l), Some(r)) = (skin_under(performer, "LASI"), skin_under(performer, "RASI")) {
        out.insert("leg_length".to_string(), (l - malleolus).norm());
        out.insert("asis_distance".to_string(), (l - r).norm());
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The measurements exist, are positive and have adult sizes (a few cm tolerance: anthropometry).
    #[test]
    fn measurements_are_adult_sized() {
        let p = Performer::new(0.007, 1.2);
        let m = measurements(&p);
        for k in
            ["knee_width", "ankle_width", "elbow_width", "wrist_width", "hand_thickness", "leg_length", "asis_distance"]
        {
            assert!(m.get(k).is_some_and(|v| *v > 0.0), "{k}");
        }
        assert!((m["marker_diameter"] - 0.014).abs() < 1e-12);
        assert!((0.8..1.0).contains(&m["leg_length"]), "{}", m["leg_length"]);
        assert!((0.2..0.3).contains(&m["asis_distance"]), "{}", m["asis_distance"]);
    }
}
