//! The robots' joint tables: which joints a policy or operator commands (the
//! action vector) and how the coupled joints follow them.
//!
//! This is the one place that names the action layouts. The UR5 + Adapt Hand
//! items ([`ARM_JOINTS`], [`HAND_JOINTS`], [`COUPLINGS`], [`ACTION_DIM`], the
//! 21-dimensional action) are the layout the simulator, the trainers and the
//! bridge use; the Franka Panda's ([`PANDA_ARM_JOINTS`] and its limits,
//! [`PANDA_READY`], the Franka Hand's [`PANDA_FINGER_JOINTS`]) sit beside
//! them. [`RobotTable`] gathers one robot's layout ([`UR5_ADAPT_HAND`],
//! [`FRANKA`], [`FRANKA_ADAPT_HAND`]). The URDFs in `assets/` carry the same
//! couplings as `mimic` tags and the joint limits, and tests check the two
//! agree.

/// Number of UR5 arm joints.
pub const ARM_DOF: usize = 6;
/// Number of actuated hand joints (2 wrist + 13 finger).
pub const HAND_DOF: usize = 15;
/// Length of an action: 6 arm joint targets then 15 hand joint targets.
pub const ACTION_DIM: usize = ARM_DOF + HAND_DOF;

/// The UR5 joints, base to flange.
pub const ARM_JOINTS: [&str; ARM_DOF] = [
    "shoulder_pan_joint",
    "shoulder_lift_joint",
    "elbow_joint",
    "wrist_1_joint",
    "wrist_2_joint",
    "wrist_3_joint",
];

/// The actuated Adapt Hand joints, in action order.
pub const HAND_JOINTS: [&str; HAND_DOF] = [
    "wrist_pitch_joint",
    "wrist_yaw_joint",
    "thumb_cmc1_joint",
    "thumb_cmc2_joint",
    "thumb_mcp_joint",
    "thumb_ip_joint",
    "index_spread_joint",
    "index_mcp_joint",
    "index_pip_joint",
    "middle_mcp_joint",
    "middle_pip_joint",
    "ring_mcp_joint",
    "ring_pip_joint",
    "little_mcp_joint",
    "little_pip_joint",
];

/// A joint that is not commanded but follows a leader: `q = ratio * q_leader`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Coupling {
    /// The following joint.
    pub follower: &'static str,
    /// The action joint it follows.
    pub leader: &'static str,
    /// `q_follower = ratio * q_leader`.
    pub ratio: f64,
}

/// The 7 coupled joints: one spread motor drives all four spreads (index 1,
/// middle 0, ring -1, little -1.5) and each DIP equals its PIP.
pub const COUPLINGS: [Coupling; 7] = [
    Coupling {
        follower: "middle_spread_joint",
        leader: "index_spread_joint",
        ratio: 0.0,
    },
    Coupling {
        follower: "ring_spread_joint",
        leader: "index_spread_joint",
        ratio: -1.0,
    },
    Coupling {
        follower: "little_spread_joint",
        leader: "index_spread_joint",
        ratio: -1.5,
    },
    Coupling {
        follower: "index_dip_joint",
        leader: "index_pip_joint",
        ratio: 1.0,
    },
    Coupling {
        follower: "middle_dip_joint",
        leader: "middle_pip_joint",
        ratio: 1.0,
    },
    Coupling {
        follower: "ring_dip_joint",
        leader: "ring_pip_joint",
        ratio: 1.0,
    },
    Coupling {
        follower: "little_dip_joint",
        leader: "little_pip_joint",
        ratio: 1.0,
    },
];

/// Fingertip frames (fixed links at the end of each distal segment).
pub const FINGERTIPS: [&str; 5] = [
    "thumb_tip",
    "index_tip",
    "middle_tip",
    "ring_tip",
    "little_tip",
];

/// The 21 action joint names in order: arm then hand.
pub fn action_joints() -> impl Iterator<Item = &'static str> {
    ARM_JOINTS.iter().chain(HAND_JOINTS.iter()).copied()
}

/// Index of a joint in the action vector, if it is an action joint.
pub fn action_index(name: &str) -> Option<usize> {
    action_joints().position(|j| j == name)
}

/// Number of Franka Panda arm joints.
pub const PANDA_ARM_DOF: usize = 7;

/// The Panda joints, base to flange.
pub const PANDA_ARM_JOINTS: [&str; PANDA_ARM_DOF] = [
    "panda_joint1",
    "panda_joint2",
    "panda_joint3",
    "panda_joint4",
    "panda_joint5",
    "panda_joint6",
    "panda_joint7",
];

/// Panda joint position limits `(lower, upper)`, rad (Franka's datasheet).
pub const PANDA_LIMITS: [(f64, f64); PANDA_ARM_DOF] = [
    (-2.8973, 2.8973),
    (-1.7628, 1.7628),
    (-2.8973, 2.8973),
    (-3.0718, -0.0698),
    (-2.8973, 2.8973),
    (-0.0175, 3.7525),
    (-2.8973, 2.8973),
];

/// Panda joint velocity limits, rad/s.
pub const PANDA_VELOCITY_LIMITS: [f64; PANDA_ARM_DOF] =
    [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61];

/// Panda joint torque limits, N m.
pub const PANDA_EFFORT_LIMITS: [f64; PANDA_ARM_DOF] = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0];

/// The Panda's ready pose `(0, -pi/4, 0, -3pi/4, 0, pi/2, pi/4)`, rad: the
/// default start of its inverse kinematics.
pub const PANDA_READY: [f64; PANDA_ARM_DOF] = [
    0.0,
    -std::f64::consts::FRAC_PI_4,
    0.0,
    -3.0 * std::f64::consts::FRAC_PI_4,
    0.0,
    std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_4,
];

/// The Franka Hand's commanded finger joint (prismatic, 0..0.04 m).
pub const PANDA_FINGER_JOINTS: [&str; 1] = ["panda_finger_joint1"];

/// Finger travel of the Franka Hand, m per finger.
pub const PANDA_FINGER_TRAVEL: (f64, f64) = (0.0, 0.04);

/// The second finger mirrors the first (a URDF `mimic`).
pub const PANDA_FINGER_COUPLINGS: [Coupling; 1] = [Coupling {
    follower: "panda_finger_joint2",
    leader: "panda_finger_joint1",
    ratio: 1.0,
}];

/// One robot's joint layout: what [`crate::kinematics::RobotModel`] checks a
/// URDF against. The action vector is [`RobotTable::arm_joints`] then
/// [`RobotTable::hand_joints`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RobotTable {
    /// The name the command line uses (`ur5-adapt-hand`, `franka`, ...).
    pub name: &'static str,
    /// The URDF's root link, the frame poses are given in.
    pub base_link: &'static str,
    /// The arm's flange link, where arm FK ends and the hand is mounted.
    pub flange: &'static str,
    /// The arm joints, base to flange (revolute).
    pub arm_joints: &'static [&'static str],
    /// The commanded hand joints, in action order after the arm.
    pub hand_joints: &'static [&'static str],
    /// Those of the hand joints that are prismatic; the others are revolute.
    pub prismatic: &'static [&'static str],
    /// The joints that follow a hand joint.
    pub couplings: &'static [Coupling],
    /// Fingertip links (none for a parallel gripper).
    pub fingertips: &'static [&'static str],
    /// The link the fingers leave from: base to it is one rigid chain of
    /// arm (and wrist) joints, which the simulator moves kinematically.
    pub hand_root: &'static str,
    /// The tool centre point between a parallel gripper's pads (`None` for
    /// a hand, whose grasp centre comes from its fingertips).
    pub tcp: Option<&'static str>,
}

impl RobotTable {
    /// Number of arm joints.
    pub fn arm_dof(&self) -> usize {
        self.arm_joints.len()
    }

    /// Length of the action vector (arm then hand joints).
    pub fn action_dim(&self) -> usize {
        self.arm_joints.len() + self.hand_joints.len()
    }

    /// The action joint names in order: arm then hand.
    pub fn action_joints(&self) -> impl Iterator<Item = &'static str> {
        self.arm_joints
            .iter()
            .chain(self.hand_joints.iter())
            .copied()
    }

    /// Index of a joint in the action vector, if it is an action joint.
    pub fn action_index(&self, name: &str) -> Option<usize> {
        self.action_joints().position(|j| j == name)
    }
}

/// The UR5 with the Adapt Hand on tool0 (the 21-entry action above).
pub const UR5_ADAPT_HAND: RobotTable = RobotTable {
    name: "ur5-adapt-hand",
    base_link: "base_link",
    flange: "tool0",
    arm_joints: &ARM_JOINTS,
    hand_joints: &HAND_JOINTS,
    prismatic: &[],
    couplings: &COUPLINGS,
    fingertips: &FINGERTIPS,
    hand_root: "palm",
    tcp: None,
};

/// The Franka Panda with the Franka Hand: 7 arm joints + 1 finger (8 actions).
pub const FRANKA: RobotTable = RobotTable {
    name: "franka",
    base_link: "panda_link0",
    flange: "panda_link8",
    arm_joints: &PANDA_ARM_JOINTS,
    hand_joints: &PANDA_FINGER_JOINTS,
    prismatic: &PANDA_FINGER_JOINTS,
    couplings: &PANDA_FINGER_COUPLINGS,
    fingertips: &[],
    hand_root: "panda_hand",
    tcp: Some("panda_hand_tcp"),
};

/// The Franka Panda with the Adapt Hand on panda_link8: 7 + 15 actions.
pub const FRANKA_ADAPT_HAND: RobotTable = RobotTable {
    name: "franka-adapt-hand",
    base_link: "panda_link0",
    flange: "panda_link8",
    arm_joints: &PANDA_ARM_JOINTS,
    hand_joints: &HAND_JOINTS,
    prismatic: &[],
    couplings: &COUPLINGS,
    fingertips: &FINGERTIPS,
    hand_root: "palm",
    tcp: None,
};

/// Every robot table, the default (UR5 + Adapt Hand) first.
pub const ROBOTS: [&RobotTable; 3] = [&UR5_ADAPT_HAND, &FRANKA, &FRANKA_ADAPT_HAND];

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_coupling_follows_an_action_joint() {
        for c in COUPLINGS {
            assert!(
                action_index(c.leader).is_some(),
                "{} leads nothing",
                c.leader
            );
            assert!(
                action_index(c.follower).is_none(),
                "{} is commanded",
                c.follower
            );
        }
        assert_eq!(action_joints().count(), ACTION_DIM);
    }

    #[test]
    fn robot_tables_are_consistent() {
        assert_eq!(
            UR5_ADAPT_HAND.action_joints().collect::<Vec<_>>(),
            action_joints().collect::<Vec<_>>()
        );
        assert_eq!(
            (FRANKA.action_dim(), FRANKA_ADAPT_HAND.action_dim()),
            (8, 22)
        );
        for t in ROBOTS {
            for c in t.couplings {
                assert!(
                    t.action_index(c.leader).is_some(),
                    "{}: {}",
                    t.name,
                    c.leader
                );
                assert!(
                    t.action_index(c.follower).is_none(),
                    "{}: {}",
                    t.name,
                    c.follower
                );
            }
            for p in t.prismatic {
                assert!(t.hand_joints.contains(p), "{}: {p}", t.name);
            }
        }
        for (i, (lo, hi)) in PANDA_LIMITS.iter().enumerate() {
            assert!(
                lo < hi && (lo..=hi).contains(&&PANDA_READY[i]),
                "panda joint {i}"
            );
        }
    }
}
