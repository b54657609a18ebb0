//! A robot's URDF as a kinematic tree.
//!
//! [`RobotModel`] parses the URDF (urdf-rs), checks it against a joint table
//! of [`crate::joints`] (a [`RobotTable`]: every action joint present, arm
//! joints revolute, every coupled joint carrying the matching `mimic` tag),
//! and evaluates link poses in the table's base link. The UR5 + Adapt Hand
//! ([`UR5_ADAPT_HAND`]) is the default; [`RobotModel::embedded_robot`] loads
//! the Franka Panda variants.
//!
//! Joint positions come in two shapes:
//! - the **action** vector (the table's arm then hand joints; for the UR5 +
//!   Adapt Hand `[f64; 21]`, [`crate::joints::action_joints`] order); couplings are
//!   applied to get the followers;
//! - the **full** vector over [`RobotModel::movable_joints`] (28 entries for
//!   the UR5 + Adapt Hand): the action joints first, in action order, then
//!   the followers.
//!
//! The fixed-size methods (`[f64; ACTION_DIM]`) are the UR5 + Adapt Hand
//! layout; the slice methods ([`Chain::pose_actions`],
//! [`RobotModel::action_ranges`], [`RobotModel::full_positions`]) check the
//! length against any table.
//!
//! For repeated evaluation build a [`Chain`] once per link
//! ([`RobotModel::chain`]); it folds fixed joints together and needs no
//! allocation per call.

use nalgebra::{Isometry3, Matrix3, Translation3, Unit, UnitQuaternion, Vector3};
use std::collections::HashMap;
use std::path::Path;

use super::KinematicsError;
use crate::joints::{RobotTable, ACTION_DIM, FRANKA, FRANKA_ADAPT_HAND, UR5_ADAPT_HAND};

/// The repository's `assets/ur5_adapt_hand.urdf`, compiled in.
pub const EMBEDDED_URDF: &str = include_str!("../../../assets/ur5_adapt_hand.urdf");
/// Source label used in errors about [`EMBEDDED_URDF`].
pub const EMBEDDED_URDF_NAME: &str = "assets/ur5_adapt_hand.urdf (embedded)";
/// The repository's `assets/franka.urdf` (Panda + Franka Hand), compiled in.
pub const EMBEDDED_FRANKA_URDF: &str = include_str!("../../../assets/franka.urdf");
/// The repository's `assets/franka_adapt_hand.urdf`, compiled in.
pub const EMBEDDED_FRANKA_ADAPT_HAND_URDF: &str =
    include_str!("../../../assets/franka_adapt_hand.urdf");

/// The compiled-in URDF of each robot table: (table name, text, error label).
const EMBEDDED: [(&str, &str, &str); 3] = [
    (UR5_ADAPT_HAND.name, EMBEDDED_URDF, EMBEDDED_URDF_NAME),
    (
        FRANKA.name,
        EMBEDDED_FRANKA_URDF,
        "assets/franka.urdf (embedded)",
    ),
    (
        FRANKA_ADAPT_HAND.name,
        EMBEDDED_FRANKA_ADAPT_HAND_URDF,
        "assets/franka_adapt_hand.urdf (embedded)",
    ),
];

/// The compiled-in URDF text of `table`'s robot (`None` for a table
/// without one).
pub fn embedded_urdf(table: &RobotTable) -> Option<&'static str> {
    EMBEDDED
        .iter()
        .find(|(name, ..)| *name == table.name)
        .map(|(_, text, _)| *text)
}

/// Tolerance for comparing mimic multipliers and limits with the joint table.
const TABLE_EPS: f64 = 1e-9;

/// The joint types the model supports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointKind {
    /// Rotation about `axis`, limited.
    Revolute,
    /// Rotation about `axis`, unlimited.
    Continuous,
    /// Translation along `axis`, limited.
    Prismatic,
    /// No motion.
    Fixed,
}

impl JointKind {
    /// The URDF type name.
    pub fn as_str(self) -> &'static str {
        match self {
            JointKind::Revolute => "revolute",
            JointKind::Continuous => "continuous",
            JointKind::Prismatic => "prismatic",
            JointKind::Fixed => "fixed",
        }
    }

    /// Whether the joint has a position variable.
    pub fn is_movable(self) -> bool {
        self != JointKind::Fixed
    }
}

/// A URDF `mimic` tag: `q = multiplier * q_leader + offset`.
#[derive(Debug, Clone, PartialEq)]
pub struct Mimic {
    /// The joint it follows.
    pub leader: String,
    /// Ratio (URDF default 1).
    pub multiplier: f64,
    /// Offset, rad (URDF default 0).
    pub offset: f64,
}

/// What drives a joint.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum JointRole {
    /// A fixed joint.
    Fixed,
    /// Commanded: entry `i` of the action vector.
    Action(usize),
    /// Follows action entry `leader`: `q = ratio * action[leader]`.
    Coupled {
        /// Action index of the leader.
        leader: usize,
        /// Coupling ratio.
        ratio: f64,
    },
}

/// One joint of the tree.
#[derive(Debug, Clone, PartialEq)]
pub struct Joint {
    /// URDF name.
    pub name: String,
    /// Type.
    pub kind: JointKind,
    /// Parent link name.
    pub parent: String,
    /// Child link name.
    pub child: String,
    /// Child frame at q = 0 in the parent link frame.
    pub origin: Isometry3<f64>,
    /// Unit motion axis in the joint frame.
    pub axis: Unit<Vector3<f64>>,
    /// Position limits `(lower, upper)` of revolute/prismatic joints.
    pub limits: Option<(f64, f64)>,
    /// Velocity limit from the URDF (0 when absent).
    pub velocity_limit: f64,
    /// Effort limit from the URDF (0 when absent).
    pub effort_limit: f64,
    /// The URDF `mimic` tag, if any.
    pub mimic: Option<Mimic>,
    /// Action entry or coupling that drives it.
    pub role: JointRole,
    /// Index in [`RobotModel::movable_joints`] order, if movable.
    pub movable_index: Option<usize>,
    parent_link: usize,
    child_link: usize,
}

impl Joint {
    /// Transform from the parent link frame to the child link frame at `q`.
    pub fn transform(&self, q: f64) -> Isometry3<f64> {
        self.origin * motion(self.kind, &self.axis, q)
    }
}

fn motion(kind: JointKind, axis: &Unit<Vector3<f64>>, q: f64) -> Isometry3<f64> {
    match kind {
        JointKind::Revolute | JointKind::Continuous => Isometry3::from_parts(
            Translation3::identity(),
            UnitQuaternion::from_axis_angle(axis, q),
        ),
        JointKind::Prismatic => Isometry3::translation(axis.x * q, axis.y * q, axis.z * q),
        JointKind::Fixed => Isometry3::identity(),
    }
}

/// One link of the tree.
#[derive(Debug, Clone, PartialEq)]
pub struct Link {
    /// URDF name.
    pub name: String,
    /// Mass, kg (0 when the URDF gives no inertial).
    pub mass: f64,
    /// Inertial frame (centre of mass) in the link frame.
    pub inertial_origin: Isometry3<f64>,
    /// Inertia tensor about the centre of mass in the inertial frame, kg m².
    pub inertia: Matrix3<f64>,
    /// Index (into [`RobotModel::joints`]) of the joint whose child it is.
    pub parent_joint: Option<usize>,
}

/// URDF `rpy` (fixed-axis roll, pitch, yaw: `Rz(y) Ry(p) Rx(r)`) and `xyz`.
fn urdf_pose(p: &urdf_rs::Pose) -> Isometry3<f64> {
    let [x, y, z] = p.xyz.0;
    let [r, pi, ya] = p.rpy.0;
    Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_euler_angles(r, pi, ya),
    )
}

/// A serial chain from the base link to one link, with fixed joints folded in.
#[derive(Debug, Clone)]
pub struct Chain {
    link: String,
    n_movable: usize,
    n_action: usize,
    steps: Vec<ChainStep>,
    tail: Isometry3<f64>,
}

#[derive(Debug, Clone)]
struct ChainStep {
    origin: Isometry3<f64>,
    kind: JointKind,
    axis: Unit<Vector3<f64>>,
    movable: usize,
    action: usize,
    ratio: f64,
}

impl Chain {
    /// The link this chain ends at.
    pub fn link(&self) -> &str {
        &self.link
    }

    /// Movable-joint indices along the chain, base first.
    pub fn movable_indices(&self) -> impl Iterator<Item = usize> + '_ {
        self.steps.iter().map(|s| s.movable)
    }

    /// Pose of the link in the base link from the full joint vector.
    pub fn pose(&self, q: &[f64]) -> Result<Isometry3<f64>, KinematicsError> {
        if q.len() != self.n_movable {
            return Err(KinematicsError::WrongLength {
                expected: self.n_movable,
                got: q.len(),
            });
        }
        Ok(self.eval(|s| q[s.movable]))
    }

    /// Pose of the link in the base link from a UR5 + Adapt Hand layout action
    /// vector (couplings applied). For a model of another table, entries past
    /// its action length are ignored and missing ones read as 0: use
    /// [`Chain::pose_actions`] there.
    pub fn pose_action(&self, action: &[f64; ACTION_DIM]) -> Isometry3<f64> {
        self.eval(|s| s.ratio * action.get(s.action).copied().unwrap_or(0.0))
    }

    /// Pose of the link in the base link from the model's action vector
    /// (couplings applied); its length must be the table's action length.
    pub fn pose_actions(&self, action: &[f64]) -> Result<Isometry3<f64>, KinematicsError> {
        if action.len() != self.n_action {
            return Err(KinematicsError::WrongLength {
                expected: self.n_action,
                got: action.len(),
            });
        }
        Ok(self.eval(|s| s.ratio * action[s.action]))
    }

    fn eval(&self, q_of: impl Fn(&ChainStep) -> f64) -> Isometry3<f64> {
        let mut t = Isometry3::identity();
        for s in &self.steps {
            t = t * s.origin * motion(s.kind, &s.axis, q_of(s));
        }
        t * self.tail
    }
}

/// A robot's kinematic tree, validated against its [`RobotTable`].
#[derive(Debug, Clone)]
pub struct RobotModel {
    name: String,
    table: &'static RobotTable,
    links: Vec<Link>,
    joints: Vec<Joint>,
    link_index: HashMap<String, usize>,
    joint_index: HashMap<String, usize>,
    /// Joints in parent-before-child order.
    order: Vec<usize>,
    /// Joint index of each movable index.
    movable: Vec<usize>,
    fingertips: Vec<Chain>,
}

impl RobotModel {
    /// Reads a URDF file and validates it as the UR5 + Adapt Hand.
    pub fn load(path: impl AsRef<Path>) -> Result<Self, KinematicsError> {
        Self::load_robot(path, &UR5_ADAPT_HAND)
    }

    /// Reads a URDF file and validates it against `table`.
    pub fn load_robot(
        path: impl AsRef<Path>,
        table: &'static RobotTable,
    ) -> Result<Self, KinematicsError> {
        let path = path.as_ref();
        let text = std::fs::read_to_string(path).map_err(|e| KinematicsError::Io {
            path: path.display().to_string(),
            message: e.to_string(),
        })?;
        Self::from_urdf_robot(&text, &path.display().to_string(), table)
    }

    /// The model of the URDF compiled in for `table` (`assets/<robot>.urdf`).
    pub fn embedded_robot(table: &'static RobotTable) -> Result<Self, KinematicsError> {
        let Some((_, text, label)) = EMBEDDED.iter().find(|(name, ..)| *name == table.name) else {
            return Err(KinematicsError::Invalid {
                source_name: table.name.to_string(),
                message: "no URDF is compiled in for this robot".to_string(),
            });
        };
        Self::from_urdf_robot(text, label, table)
    }

    /// Parses and validates URDF text (errors name it `<string>`).
    pub fn from_urdf_str(s: &str) -> Result<Self, KinematicsError> {
        Self::from_urdf_named(s, "<string>")
    }

    /// The model of [`EMBEDDED_URDF`].
    pub fn embedded() -> Result<Self, KinematicsError> {
        Self::from_urdf_named(EMBEDDED_URDF, EMBEDDED_URDF_NAME)
    }

    /// Parses and validates URDF text as the UR5 + Adapt Hand, naming it
    /// `source_name` in errors.
    pub fn from_urdf_named(s: &str, source_name: &str) -> Result<Self, KinematicsError> {
        Self::from_urdf_robot(s, source_name, &UR5_ADAPT_HAND)
    }

    /// Parses URDF text and validates it against `table`, naming it
    /// `source_name` in errors.
    pub fn from_urdf_robot(
        s: &str,
        source_name: &str,
        table: &'static RobotTable,
    ) -> Result<Self, KinematicsError> {
        let urdf = urdf_rs::read_from_string(s).map_err(|e| KinematicsError::Parse {
            source_name: source_name.to_string(),
            message: one_line(&e.to_string()),
        })?;
        build(&urdf, source_name, table)
    }

    /// The URDF robot name.
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The joint table the model was validated against.
    pub fn table(&self) -> &'static RobotTable {
        self.table
    }

    /// Length of the action vector ([`RobotTable::action_dim`]).
    pub fn action_dim(&self) -> usize {
        self.table.action_dim()
    }

    /// All links, URDF order.
    pub fn links(&self) -> &[Link] {
        &self.links
    }

    /// All joints, URDF order.
    pub fn joints(&self) -> &[Joint] {
        &self.joints
    }

    /// A link by name.
    pub fn link(&self, name: &str) -> Option<&Link> {
        self.link_index.get(name).map(|&i| &self.links[i])
    }

    /// A joint by name.
    pub fn joint(&self, name: &str) -> Option<&Joint> {
        self.joint_index.get(name).map(|&i| &self.joints[i])
    }

    /// The movable joints in full-vector order: the action joints, then the
    /// coupled followers.
    pub fn movable_joints(&self) -> impl ExactSizeIterator<Item = &Joint> + '_ {
        self.movable.iter().map(|&j| &self.joints[j])
    }

    /// Number of movable joints (length of the full joint vector).
    pub fn num_movable(&self) -> usize {
        self.movable.len()
    }

    /// `(lower, upper)` of each action joint in the UR5 + Adapt Hand layout
    /// ([`ACTION_DIM`] entries); a model of another table fills its own
    /// action entries first and `(0, 0)` after them ([`RobotModel::action_ranges`]
    /// has the model's length).
    pub fn action_limits(&self) -> [(f64, f64); ACTION_DIM] {
        let ranges = self.action_ranges();
        std::array::from_fn(|i| ranges.get(i).copied().unwrap_or((0.0, 0.0)))
    }

    /// `(lower, upper)` of each action joint (rad, or m for a prismatic
    /// finger), action order, [`RobotModel::action_dim`] entries.
    pub fn action_ranges(&self) -> Vec<(f64, f64)> {
        self.movable_joints()
            .take(self.action_dim())
            // Validation guarantees action joints are revolute/prismatic with limits.
            .map(|j| j.limits.unwrap_or((f64::NEG_INFINITY, f64::INFINITY)))
            .collect()
    }

    /// The full joint vector (see [`RobotModel::movable_joints`]) for a UR5 +
    /// Adapt Hand layout action (see [`Chain::pose_action`] for other tables).
    pub fn full_joint_positions(&self, action: &[f64; ACTION_DIM]) -> Vec<f64> {
        self.expand(|i| action.get(i).copied().unwrap_or(0.0))
    }

    /// The full joint vector for the model's action vector, whose length must
    /// be [`RobotModel::action_dim`].
    pub fn full_positions(&self, action: &[f64]) -> Result<Vec<f64>, KinematicsError> {
        if action.len() != self.action_dim() {
            return Err(KinematicsError::WrongLength {
                expected: self.action_dim(),
                got: action.len(),
            });
        }
        Ok(self.expand(|i| action[i]))
    }

    fn expand(&self, action: impl Fn(usize) -> f64) -> Vec<f64> {
        self.movable_joints()
            .map(|j| match j.role {
                JointRole::Action(i) => action(i),
                JointRole::Coupled { leader, ratio } => ratio * action(leader),
                JointRole::Fixed => 0.0,
            })
            .collect()
    }

    /// A reusable chain from the base link to `link`.
    pub fn chain(&self, link: &str) -> Result<Chain, KinematicsError> {
        let &li = self
            .link_index
            .get(link)
            .ok_or_else(|| KinematicsError::UnknownLink(link.to_string()))?;
        Ok(self.chain_of(li))
    }

    fn chain_of(&self, li: usize) -> Chain {
        let mut path = Vec::new();
        let mut cur = li;
        while let Some(j) = self.links[cur].parent_joint {
            path.push(j);
            cur = self.joints[j].parent_link;
        }
        path.reverse();
        let mut steps = Vec::new();
        let mut acc = Isometry3::identity();
        for j in path {
            let joint = &self.joints[j];
            acc *= joint.origin;
            let Some(movable) = joint.movable_index else {
                continue;
            };
            let (action, ratio) = match joint.role {
                JointRole::Action(i) => (i, 1.0),
                JointRole::Coupled { leader, ratio } => (leader, ratio),
                JointRole::Fixed => (0, 0.0),
            };
            steps.push(ChainStep {
                origin: acc,
                kind: joint.kind,
                axis: joint.axis,
                movable,
                action,
                ratio,
            });
            acc = Isometry3::identity();
        }
        Chain {
            link: self.links[li].name.clone(),
            n_movable: self.movable.len(),
            n_action: self.action_dim(),
            steps,
            tail: acc,
        }
    }

    /// Poses of every link (indexed like [`RobotModel::links`]) in the base
    /// link from the full joint vector.
    pub fn link_poses(&self, q: &[f64]) -> Result<Vec<Isometry3<f64>>, KinematicsError> {
        if q.len() != self.movable.len() {
            return Err(KinematicsError::WrongLength {
                expected: self.movable.len(),
                got: q.len(),
            });
        }
        let mut poses = vec![Isometry3::identity(); self.links.len()];
        for &j in &self.order {
            let joint = &self.joints[j];
            let qj = joint.movable_index.map_or(0.0, |m| q[m]);
            poses[joint.child_link] = poses[joint.parent_link] * joint.transform(qj);
        }
        Ok(poses)
    }

    /// Pose of `link` in the base link from the full joint vector.
    pub fn link_pose(&self, link: &str, q: &[f64]) -> Result<Isometry3<f64>, KinematicsError> {
        self.chain(link)?.pose(q)
    }

    /// Pose of `link` in the base link from a UR5 + Adapt Hand layout action.
    pub fn link_pose_action(
        &self,
        link: &str,
        action: &[f64; ACTION_DIM],
    ) -> Result<Isometry3<f64>, KinematicsError> {
        Ok(self.chain(link)?.pose_action(action))
    }

    /// Fingertip poses in the base link from a UR5 + Adapt Hand layout
    /// action, [`crate::joints::FINGERTIPS`] order (thumb first); identity for a
    /// table without fingertips.
    pub fn fingertip_poses(&self, action: &[f64; ACTION_DIM]) -> [Isometry3<f64>; 5] {
        std::array::from_fn(|i| {
            self.fingertips
                .get(i)
                .map_or_else(Isometry3::identity, |c| c.pose_action(action))
        })
    }

    /// Total mass of `link` and everything below it, kg.
    pub fn subtree_mass(&self, link: &str) -> Result<f64, KinematicsError> {
        let &root = self
            .link_index
            .get(link)
            .ok_or_else(|| KinematicsError::UnknownLink(link.to_string()))?;
        let mut total = self.links[root].mass;
        let mut stack = vec![root];
        while let Some(l) = stack.pop() {
            for j in self.joints.iter().filter(|j| j.parent_link == l) {
                total += self.links[j.child_link].mass;
                stack.push(j.child_link);
            }
        }
        Ok(total)
    }

    /// Mass carried on the flange (tool0, panda_link8: the hand with its
    /// mount), kg.
    pub fn hand_mass(&self) -> f64 {
        // The flange exists (validated).
        self.subtree_mass(self.table.flange).unwrap_or(0.0)
    }
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

fn build(
    urdf: &urdf_rs::Robot,
    source: &str,
    table: &'static RobotTable,
) -> Result<RobotModel, KinematicsError> {
    let invalid = |message: String| KinematicsError::Invalid {
        source_name: source.to_string(),
        message,
    };

    let mut links = Vec::with_capacity(urdf.links.len());
    let mut link_index = HashMap::new();
    for l in &urdf.links {
        if link_index.insert(l.name.clone(), links.len()).is_some() {
            return Err(invalid(format!("link `{}` is defined twice", l.name)));
        }
        let i = &l.inertial.inertia;
        links.push(Link {
            name: l.name.clone(),
            mass: l.inertial.mass.value,
            inertial_origin: urdf_pose(&l.inertial.origin),
            inertia: Matrix3::new(
                i.ixx, i.ixy, i.ixz, i.ixy, i.iyy, i.iyz, i.ixz, i.iyz, i.izz,
            ),
            parent_joint: None,
        });
    }

    let coupling = |name: &str| table.couplings.iter().find(|c| c.follower == name);
    let mut joints = Vec::with_capacity(urdf.joints.len());
    let mut joint_index = HashMap::new();
    for (ji, j) in urdf.joints.iter().enumerate() {
        if joint_index.insert(j.name.clone(), ji).is_some() {
            return Err(invalid(format!("joint `{}` is defined twice", j.name)));
        }
        let kind = match j.joint_type {
            urdf_rs::JointType::Revolute => JointKind::Revolute,
            urdf_rs::JointType::Continuous => JointKind::Continuous,
            urdf_rs::JointType::Prismatic => JointKind::Prismatic,
            urdf_rs::JointType::Fixed => JointKind::Fixed,
            ref other => {
                return Err(invalid(
                    format!("joint `{}` has unsupported type {other:?}", j.name).to_lowercase(),
                ));
            }
        };
        let find = |l: &str, what: &str| {
            link_index.get(l).copied().ok_or_else(|| {
                invalid(format!(
                    "joint `{}` names unknown {what} link `{l}`",
                    j.name
                ))
            })
        };
        let parent_link = find(&j.parent.link, "parent")?;
        let child_link = find(&j.child.link, "child")?;
        if links[child_link].parent_joint.is_some() {
            return Err(invalid(format!(
                "link `{}` is the child of two joints",
                j.child.link
            )));
        }
        links[child_link].parent_joint = Some(ji);

        let axis_v = Vector3::from(j.axis.xyz.0);
        let axis = if kind.is_movable() {
            Unit::try_new(axis_v, 1e-9)
                .ok_or_else(|| invalid(format!("joint `{}` has a zero axis", j.name)))?
        } else {
            Unit::try_new(axis_v, 1e-9).unwrap_or(Vector3::x_axis())
        };
        let limits = match kind {
            JointKind::Revolute | JointKind::Prismatic => {
                let (lo, hi) = (j.limit.lower, j.limit.upper);
                if !(lo.is_finite() && hi.is_finite() && lo <= hi) {
                    return Err(invalid(format!(
                        "joint `{}` has invalid limits [{lo}, {hi}]",
                        j.name
                    )));
                }
                Some((lo, hi))
            }
            _ => None,
        };
        let mimic = j.mimic.as_ref().map(|m| Mimic {
            leader: m.joint.clone(),
            multiplier: m.multiplier.unwrap_or(1.0),
            offset: m.offset.unwrap_or(0.0),
        });

        let role = if !kind.is_movable() {
            if mimic.is_some() {
                return Err(invalid(format!("fixed joint `{}` has a mimic tag", j.name)));
            }
            JointRole::Fixed
        } else if let Some(i) = table.action_index(&j.name) {
            let want = if table.prismatic.contains(&j.name.as_str()) {
                JointKind::Prismatic
            } else {
                JointKind::Revolute
            };
            if kind != want {
                return Err(invalid(format!(
                    "action joint `{}` is {}, not {}",
                    j.name,
                    kind.as_str(),
                    want.as_str()
                )));
            }
            if let Some(m) = &mimic {
                return Err(invalid(format!(
                    "action joint `{}` mimics `{}`",
                    j.name, m.leader
                )));
            }
            if let Some((lo, hi)) = limits.filter(|(lo, hi)| hi - lo <= 0.0) {
                return Err(invalid(format!(
                    "action joint `{}` has an empty range [{lo}, {hi}]",
                    j.name
                )));
            }
            JointRole::Action(i)
        } else if let Some(c) = coupling(&j.name) {
            let Some(m) = &mimic else {
                return Err(invalid(format!(
                    "joint `{}` should follow `{}` x {} (the {} couplings) but has no mimic tag",
                    j.name, c.leader, c.ratio, table.name
                )));
            };
            if m.leader != c.leader
                || (m.multiplier - c.ratio).abs() > TABLE_EPS
                || m.offset.abs() > TABLE_EPS
            {
                return Err(invalid(format!(
                    "joint `{}` mimics `{}` x {} + {} but the {} couplings say `{}` x {}",
                    j.name, m.leader, m.multiplier, m.offset, table.name, c.leader, c.ratio
                )));
            }
            let leader = table.action_index(c.leader).unwrap_or(0);
            JointRole::Coupled {
                leader,
                ratio: c.ratio,
            }
        } else {
            return Err(invalid(format!(
                "movable joint `{}` is neither an action joint nor coupled in the {} table",
                j.name, table.name
            )));
        };

        joints.push(Joint {
            name: j.name.clone(),
            kind,
            parent: j.parent.link.clone(),
            child: j.child.link.clone(),
            origin: urdf_pose(&j.origin),
            axis,
            limits,
            velocity_limit: j.limit.velocity,
            effort_limit: j.limit.effort,
            mimic,
            role,
            movable_index: None,
            parent_link,
            child_link,
        });
    }

    // Every action joint and coupled joint must be present.
    for name in table
        .action_joints()
        .chain(table.couplings.iter().map(|c| c.follower))
    {
        if !joint_index.contains_key(name) {
            return Err(invalid(format!(
                "joint `{name}` from the robot table is missing"
            )));
        }
    }
    // Follower ranges must hold ratio x leader range.
    for c in table.couplings {
        let lead = joints[joint_index[c.leader]].limits;
        let fol = joints[joint_index[c.follower]].limits;
        if let (Some((llo, lhi)), Some((flo, fhi))) = (lead, fol) {
            let (a, b) = (c.ratio * llo, c.ratio * lhi);
            let (lo, hi) = (a.min(b), a.max(b));
            if lo < flo - TABLE_EPS || hi > fhi + TABLE_EPS {
                return Err(invalid(format!(
                    "joint `{}` limits [{flo}, {fhi}] do not hold {} x `{}` range [{lo}, {hi}]",
                    c.follower, c.ratio, c.leader
                )));
            }
        }
    }

    // Tree: one root, the table's base link, reaching every link.
    let roots: Vec<usize> = (0..links.len())
        .filter(|&l| links[l].parent_joint.is_none())
        .collect();
    let root = match roots.as_slice() {
        [r] => *r,
        [] => return Err(invalid("the joints form a cycle: no root link".to_string())),
        many => {
            let names: Vec<&str> = many.iter().map(|&l| links[l].name.as_str()).collect();
            return Err(invalid(format!("several root links: {}", names.join(", "))));
        }
    };
    if links[root].name != table.base_link {
        return Err(invalid(format!(
            "the root link is `{}`, expected `{}`",
            links[root].name, table.base_link
        )));
    }
    let mut order = Vec::with_capacity(joints.len());
    let mut queue = std::collections::VecDeque::from([root]);
    while let Some(l) = queue.pop_front() {
        for (ji, j) in joints
            .iter()
            .enumerate()
            .filter(|(_, j)| j.parent_link == l)
        {
            order.push(ji);
            queue.push_back(j.child_link);
        }
    }
    if order.len() != joints.len() {
        return Err(invalid(
            "some links are not connected to the root link (a cycle)".to_string(),
        ));
    }
    for name in table.fingertips.iter().chain([table.flange].iter()) {
        if !link_index.contains_key(*name) {
            return Err(invalid(format!("link `{name}` is missing")));
        }
    }

    // Movable order: action joints (action order), then followers (URDF order).
    let mut movable: Vec<usize> = table.action_joints().map(|n| joint_index[n]).collect();
    movable
        .extend((0..joints.len()).filter(|&j| matches!(joints[j].role, JointRole::Coupled { .. })));
    for (m, &j) in movable.iter().enumerate() {
        joints[j].movable_index = Some(m);
    }

    let mut model = RobotModel {
        name: urdf.name.clone(),
        table,
        links,
        joints,
        link_index,
        joint_index,
        order,
        movable,
        fingertips: Vec::new(),
    };
    model.fingertips = table
        .fingertips
        .iter()
        .map(|f| model.chain_of(model.link_index[*f]))
        .collect();
    Ok(model)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::joints;

    #[test]
    fn rpy_is_fixed_axis_roll_pitch_yaw() {
        let p = urdf_rs::Pose {
            xyz: urdf_rs::Vec3([0.0; 3]),
            rpy: urdf_rs::Vec3([0.1, 0.2, 0.3]),
        };
        let r = urdf_pose(&p).rotation;
        let expect = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3)
            * UnitQuaternion::from_axis_angle(&Vector3::y_axis(), 0.2)
            * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), 0.1);
        assert!(r.angle_to(&expect) < 1e-12);
    }

    #[test]
    fn embedded_model_loads() {
        let m = RobotModel::embedded().unwrap();
        assert_eq!(m.num_movable(), 28);
        let names: Vec<&str> = m
            .movable_joints()
            .take(ACTION_DIM)
            .map(|j| j.name.as_str())
            .collect();
        assert_eq!(names, joints::action_joints().collect::<Vec<_>>());
    }
}
