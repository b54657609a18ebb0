//! Human finger angles from tracked joint transforms, and the inverse: a
//! human hand skeleton that turns angles into ARKit-style joint transforms.
//!
//! Angles come from joint *positions* only, in a palm frame built from the
//! wrist, the middle knuckle and the index and little knuckles, so they do
//! not depend on how a headset orients each joint's axes. Conventions
//! (right hand; the left hand is mirrored through the palm plane):
//!
//! - palm frame: x from the wrist to the middle knuckle, y towards the thumb
//!   side, z out of the back of the hand;
//! - flexion is positive when a bone curls towards the palm (-z);
//! - spread (abduction) is positive towards the thumb;
//! - the thumb's CMC has a flexion (towards the palm) and an abduction (away
//!   from the index, in the thumb's base frame) angle.
//!
//! [`HandSkeleton::joints`] places joints exactly as [`HandAngles::from_hand`]
//! reads them back, so the two round-trip.

use nalgebra::{Matrix3, Matrix4, Rotation3, Vector3};

use crate::tracking::{Hand, Side, HAND_JOINT_COUNT};

/// Names of the human angles, in [`HandAngles::to_array`] order.
pub const HUMAN_ANGLES: [&str; 20] = [
    "thumb_cmc_flex",
    "thumb_cmc_abd",
    "thumb_mcp",
    "thumb_ip",
    "index_spread",
    "index_mcp",
    "index_pip",
    "index_dip",
    "middle_spread",
    "middle_mcp",
    "middle_pip",
    "middle_dip",
    "ring_spread",
    "ring_mcp",
    "ring_pip",
    "ring_dip",
    "little_spread",
    "little_mcp",
    "little_pip",
    "little_dip",
];

/// Index of a human angle name in [`HUMAN_ANGLES`].
pub fn human_angle_index(name: &str) -> Option<usize> {
    HUMAN_ANGLES.iter().position(|n| *n == name)
}

/// Joint indices (in [`crate::tracking::JOINT_NAMES`]) of the thumb chain:
/// knuckle (CMC), intermediate base (MCP), intermediate tip (IP), tip.
const THUMB: [usize; 4] = [1, 2, 3, 4];

/// Joint indices of finger `f` (0 index .. 3 little): metacarpal, knuckle
/// (MCP), intermediate base (PIP), intermediate tip (DIP), tip.
fn finger_joints(f: usize) -> [usize; 5] {
    let b = 5 + 5 * f;
    [b, b + 1, b + 2, b + 3, b + 4]
}

/// The angles of one finger (radians).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FingerAngles {
    /// Abduction of the proximal bone from the metacarpal, towards the thumb.
    pub spread: f32,
    /// MCP flexion.
    pub mcp: f32,
    /// PIP flexion.
    pub pip: f32,
    /// DIP flexion.
    pub dip: f32,
}

/// The angles of the thumb (radians).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ThumbAngles {
    /// CMC flexion towards the palm.
    pub cmc_flex: f32,
    /// CMC abduction in the thumb's base frame.
    pub cmc_abd: f32,
    /// MCP flexion.
    pub mcp: f32,
    /// IP flexion.
    pub ip: f32,
}

/// Every angle of one hand.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct HandAngles {
    /// The thumb.
    pub thumb: ThumbAngles,
    /// Index, middle, ring, little.
    pub fingers: [FingerAngles; 4],
}

/// Unit vector, or `None` for a zero-length bone.
fn unit(v: Vector3<f32>) -> Option<Vector3<f32>> {
    let n = v.norm();
    (n > 1e-6 && n.is_finite()).then(|| v / n)
}

fn position(m: &Matrix4<f32>) -> Vector3<f32> {
    Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)])
}

/// Flexion (about `axis_y`) and abduction (about `z`) of `bone` in the frame
/// (`x`, `y`, `z`): the angles of `Rz(abd) * Ry(flex) * x`.
fn flex_abd(bone: Vector3<f32>, x: Vector3<f32>, y: Vector3<f32>, z: Vector3<f32>) -> (f32, f32) {
    let (u, v, w) = (bone.dot(&x), bone.dot(&y), bone.dot(&z));
    ((-w).atan2((u * u + v * v).sqrt()), v.atan2(u))
}

/// Flexion of `next` relative to `prev` about the common axis `y`.
fn hinge(prev: Vector3<f32>, next: Vector3<f32>, y: Vector3<f32>) -> f32 {
    let z = prev.cross(&y);
    (-next.dot(&z)).atan2(next.dot(&prev))
}

/// Why angles could not be read from a hand.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AngleError {
    /// Two joints that define a bone or the palm coincide.
    #[error("degenerate hand: joints {0} and {1} coincide")]
    Degenerate(usize, usize),
}

/// Wrist-local joint positions of `hand`, mirrored into a right hand when
/// `side` is left (reflected through the plane that holds the wrist-to-middle
/// direction and the palm normal).
fn right_hand_positions(hand: &Hand, side: Side) -> [Vector3<f32>; HAND_JOINT_COUNT] {
    let mut p: [Vector3<f32>; HAND_JOINT_COUNT] =
        std::array::from_fn(|i| position(&hand.joints[i]));
    if side == Side::Left {
        let x = unit(p[11] - p[0]).unwrap_or(Vector3::x());
        let across = p[6] - p[21];
        if let Some(y) = unit(across - x * x.dot(&across)) {
            for v in p.iter_mut() {
                *v -= y * (2.0 * v.dot(&y));
            }
        }
    }
    p
}

/// The palm frame (columns x, y, z) of right-hand joint positions `p`.
fn palm_frame(p: &[Vector3<f32>; HAND_JOINT_COUNT]) -> Result<Matrix3<f32>, AngleError> {
    let x = unit(p[11] - p[0]).ok_or(AngleError::Degenerate(0, 11))?;
    let z = unit(x.cross(&(p[6] - p[21]))).ok_or(AngleError::Degenerate(6, 21))?;
    let y = z.cross(&x);
    Ok(Matrix3::from_columns(&[x, y, z]))
}

/// The fixed orientation of the thumb's base frame in the palm frame: its x
/// points from the CMC forward, towards the thumb side and into the palm.
fn thumb_base() -> Rotation3<f32> {
    Rotation3::from_axis_angle(&Vector3::x_axis(), -0.6)
        * Rotation3::from_axis_angle(&Vector3::z_axis(), 0.7)
}

impl HandAngles {
    /// Reads the angles of `hand` (the operator's `side` hand).
    pub fn from_hand(hand: &Hand, side: Side) -> Result<Self, AngleError> {
        let raw = right_hand_positions(hand, side);
        let palm = palm_frame(&raw)?;
        // Bone vectors in the palm frame.
        let p = |i: usize| palm.transpose() * raw[i];
        let bone = |a: usize, b: usize| unit(p(b) - p(a)).ok_or(AngleError::Degenerate(a, b));
        let mut out = HandAngles::default();

        let tb = thumb_base();
        let (tx, ty, tz) = (tb * Vector3::x(), tb * Vector3::y(), tb * Vector3::z());
        let c0 = bone(THUMB[0], THUMB[1])?;
        let c1 = bone(THUMB[1], THUMB[2])?;
        let c2 = bone(THUMB[2], THUMB[3])?;
        let (cmc_flex, cmc_abd) = flex_abd(c0, tx, ty, tz);
        let axis = unit(tz.cross(&c0)).unwrap_or(ty);
        out.thumb = ThumbAngles {
            cmc_flex,
            cmc_abd,
            mcp: hinge(c0, c1, axis),
            ip: hinge(c1, c2, axis),
        };

        for (f, angles) in out.fingers.iter_mut().enumerate() {
            let j = finger_joints(f);
            let b0 = bone(j[0], j[1])?;
            let b1 = bone(j[1], j[2])?;
            let b2 = bone(j[2], j[3])?;
            let b3 = bone(j[3], j[4])?;
            // The metacarpal frame: x along the metacarpal, z the palm normal.
            let z0 = unit(Vector3::z() - b0 * b0.z).unwrap_or(Vector3::z());
            let y0 = z0.cross(&b0);
            let (mcp, spread) = flex_abd(b1, b0, y0, z0);
            let axis = unit(z0.cross(&b1)).unwrap_or(y0);
            *angles = FingerAngles {
                spread,
                mcp,
                pip: hinge(b1, b2, axis),
                dip: hinge(b2, b3, axis),
            };
        }
        Ok(out)
    }

    /// The palm frame of `hand` (columns x, y, z, wrist-local), as a right
    /// hand: a left hand's frame comes with its y axis mirrored, so vectors
    /// expressed in it read as a right hand's.
    pub fn palm_rotation(hand: &Hand, side: Side) -> Result<Matrix3<f32>, AngleError> {
        let raw: [Vector3<f32>; HAND_JOINT_COUNT] =
            std::array::from_fn(|i| position(&hand.joints[i]));
        let palm = palm_frame(&raw)?;
        Ok(match side {
            Side::Right => palm,
            // Same x and y (towards the thumb), z mirrored.
            Side::Left => {
                let z: Vector3<f32> = -palm.column(2);
                Matrix3::from_columns(&[
                    palm.column(0).into_owned(),
                    palm.column(1).into_owned(),
                    z,
                ])
            }
        })
    }

    /// The angles in [`HUMAN_ANGLES`] order.
    pub fn to_array(&self) -> [f32; 20] {
        let mut a = [0.0; 20];
        let t = self.thumb;
        a[..4].copy_from_slice(&[t.cmc_flex, t.cmc_abd, t.mcp, t.ip]);
        for (f, g) in self.fingers.iter().enumerate() {
            a[4 + 4 * f..8 + 4 * f].copy_from_slice(&[g.spread, g.mcp, g.pip, g.dip]);
        }
        a
    }

    /// Angles from an array in [`HUMAN_ANGLES`] order.
    pub fn from_array(a: &[f32; 20]) -> Self {
        let mut out = HandAngles {
            thumb: ThumbAngles {
                cmc_flex: a[0],
                cmc_abd: a[1],
                mcp: a[2],
                ip: a[3],
            },
            ..Default::default()
        };
        for (f, g) in out.fingers.iter_mut().enumerate() {
            let b = 4 + 4 * f;
            *g = FingerAngles {
                spread: a[b],
                mcp: a[b + 1],
                pip: a[b + 2],
                dip: a[b + 3],
            };
        }
        out
    }
}

/// Geometry of a human hand in its palm frame (metres), used to synthesise
/// tracking frames from angles.
#[derive(Debug, Clone, PartialEq)]
pub struct HandSkeleton {
    /// Metacarpal base of index, middle, ring, little.
    pub metacarpal_base: [Vector3<f32>; 4],
    /// Knuckle (MCP) of index, middle, ring, little.
    pub knuckle: [Vector3<f32>; 4],
    /// Proximal, middle, distal bone lengths of index, middle, ring, little.
    pub phalanges: [[f32; 3]; 4],
    /// Thumb CMC position.
    pub thumb_cmc: Vector3<f32>,
    /// Thumb metacarpal, proximal, distal lengths.
    pub thumb_bones: [f32; 3],
}

impl Default for HandSkeleton {
    /// An adult hand of average size.
    fn default() -> Self {
        HandSkeleton {
            metacarpal_base: [
                Vector3::new(0.025, 0.018, 0.0),
                Vector3::new(0.025, 0.004, 0.0),
                Vector3::new(0.024, -0.010, 0.0),
                Vector3::new(0.022, -0.022, 0.0),
            ],
            knuckle: [
                Vector3::new(0.092, 0.024, 0.0),
                Vector3::new(0.095, 0.0, 0.0),
                Vector3::new(0.090, -0.020, 0.0),
                Vector3::new(0.080, -0.038, 0.0),
            ],
            phalanges: [
                [0.040, 0.024, 0.020],
                [0.045, 0.028, 0.021],
                [0.042, 0.027, 0.021],
                [0.033, 0.019, 0.019],
            ],
            thumb_cmc: Vector3::new(0.025, 0.028, -0.012),
            thumb_bones: [0.045, 0.032, 0.027],
        }
    }
}

/// A pose from a rotation and a position.
fn pose(r: &Rotation3<f32>, p: Vector3<f32>) -> Matrix4<f32> {
    let mut m = r.to_homogeneous();
    m[(0, 3)] = p.x;
    m[(1, 3)] = p.y;
    m[(2, 3)] = p.z;
    m
}

impl HandSkeleton {
    /// This skeleton scaled uniformly by `s` (hand size variation).
    pub fn scaled(&self, s: f32) -> Self {
        let mut out = self.clone();
        out.metacarpal_base.iter_mut().for_each(|v| *v *= s);
        out.knuckle.iter_mut().for_each(|v| *v *= s);
        out.phalanges.iter_mut().flatten().for_each(|v| *v *= s);
        out.thumb_cmc *= s;
        out.thumb_bones.iter_mut().for_each(|v| *v *= s);
        out
    }

    /// The 24 wrist-local finger joint transforms ([`crate::tracking::JOINT_NAMES`]`[1..]`)
    /// of a `side` hand with `angles`. Each joint's x axis points along the
    /// bone that follows it.
    pub fn joints(&self, angles: &HandAngles, side: Side) -> [Matrix4<f32>; HAND_JOINT_COUNT - 1] {
        let mut out = [Matrix4::identity(); HAND_JOINT_COUNT];
        let ry = |a: f32| Rotation3::from_axis_angle(&Vector3::y_axis(), a);
        let rz = |a: f32| Rotation3::from_axis_angle(&Vector3::z_axis(), a);

        let t = angles.thumb;
        let mut r = thumb_base() * rz(t.cmc_abd) * ry(t.cmc_flex);
        let mut p = self.thumb_cmc;
        let thumb_flex = [t.mcp, t.ip, 0.0];
        out[THUMB[0]] = pose(&r, p);
        for k in 0..3 {
            p += r * Vector3::x() * self.thumb_bones[k];
            r *= ry(thumb_flex[k]);
            out[THUMB[k + 1]] = pose(&r, p);
        }

        for (f, a) in angles.fingers.iter().enumerate() {
            let j = finger_joints(f);
            let base = self.metacarpal_base[f];
            let knuckle = self.knuckle[f];
            let along = (knuckle - base).normalize();
            let r0 = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[
                along,
                Vector3::z().cross(&along),
                Vector3::z(),
            ]));
            out[j[0]] = pose(&r0, base);
            let mut r = r0 * rz(a.spread) * ry(a.mcp);
            let mut p = knuckle;
            out[j[1]] = pose(&r, p);
            let flex = [a.pip, a.dip, 0.0];
            for k in 0..3 {
                p += r * Vector3::x() * self.phalanges[f][k];
                r *= ry(flex[k]);
                out[j[k + 2]] = pose(&r, p);
            }
        }
        if side == Side::Left {
            // Mirror through the palm's x-z plane: y -> -y on positions and
            // frames (keeping right-handed frames by flipping the y axis too).
            let m = Matrix4::from_diagonal(&nalgebra::Vector4::new(1.0, -1.0, 1.0, 1.0));
            for j in out.iter_mut() {
                *j = m * *j * m;
            }
        }
        std::array::from_fn(|i| out[i + 1])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn random_angles(rng: &mut rand_chacha::ChaCha8Rng) -> HandAngles {
        let mut a = [0.0f32; 20];
        a[0] = rng.random_range(0.0..1.2);
        a[1] = rng.random_range(-0.4..0.4);
        a[2] = rng.random_range(0.0..1.0);
        a[3] = rng.random_range(0.0..1.0);
        for f in 0..4 {
            a[4 + 4 * f] = rng.random_range(-0.3..0.3);
            a[5 + 4 * f] = rng.random_range(-0.2..1.4);
            a[6 + 4 * f] = rng.random_range(0.0..1.5);
            a[7 + 4 * f] = rng.random_range(0.0..1.2);
        }
        HandAngles::from_array(&a)
    }

    #[test]
    fn skeleton_and_angles_round_trip_both_hands() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let sk = HandSkeleton::default();
        for _ in 0..500 {
            let angles = random_angles(&mut rng);
            for side in Side::BOTH {
                let hand = Hand::new(Matrix4::identity(), sk.joints(&angles, side));
                let back = HandAngles::from_hand(&hand, side).expect("angles");
                for (a, b) in angles.to_array().iter().zip(back.to_array()) {
                    assert!((a - b).abs() < 1e-4, "{side}: {a} vs {b}");
                }
            }
        }
    }

    #[test]
    fn angles_do_not_depend_on_joint_axes_or_wrist_pose() {
        // Rotating every joint's own axes (not positions) leaves the angles alone.
        let sk = HandSkeleton::default();
        let angles = random_angles(&mut rand_chacha::ChaCha8Rng::seed_from_u64(9));
        let mut joints = sk.joints(&angles, Side::Right);
        let spin = Rotation3::from_euler_angles(0.3, -1.0, 2.0).to_homogeneous();
        for j in joints.iter_mut() {
            let p = j.fixed_view::<4, 1>(0, 3).into_owned();
            *j *= spin;
            j.set_column(3, &p);
        }
        let wrist = pose(
            &Rotation3::from_euler_angles(1.0, 0.2, -0.5),
            Vector3::new(0.3, 1.2, -0.4),
        );
        let back = HandAngles::from_hand(&Hand::new(wrist, joints), Side::Right).expect("angles");
        for (a, b) in angles.to_array().iter().zip(back.to_array()) {
            assert!((a - b).abs() < 1e-4);
        }
    }

    #[test]
    fn collapsed_hand_is_an_error_not_a_nan() {
        let hand = Hand::new(Matrix4::identity(), [Matrix4::identity(); 24]);
        assert!(HandAngles::from_hand(&hand, Side::Right).is_err());
    }
}
