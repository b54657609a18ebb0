//! The UR5 + Adapt Hand as one rapier3d multibody, built from the URDF.
//!
//! Every movable joint gets a position motor; the 7 coupled hand joints are
//! tied to their leaders by multibody DoF couplings (the URDF `mimic` tags),
//! so they follow mechanically rather than by a motor of their own. Robot
//! links are gravity-compensated (as the real arm's controller is) and never
//! sleep, and contacts between links of the robot itself are off.

use std::collections::HashMap;
use std::path::Path;

use dexbridge_robot::joints::{self, ACTION_DIM, ARM_DOF, COUPLINGS};
use rapier3d::prelude::*;
use rapier3d_urdf::{UrdfLoaderOptions, UrdfMultibodyOptions, UrdfRobot};

use super::SimError;

/// Collision group of the robot's colliders.
pub const ROBOT_GROUP: Group = Group::GROUP_1;

/// Motor gains for one joint.
#[derive(Debug, Clone, Copy)]
struct Gains {
    stiffness: f32,
    damping: f32,
    max_force: f32,
    model: MotorModel,
}

/// Arm joints: acceleration-based (mass-independent) stiff position servos.
const ARM_GAINS: Gains = Gains {
    stiffness: 10_000.0,
    damping: 200.0,
    max_force: f32::MAX,
    model: MotorModel::AccelerationBased,
};
/// Hand joints: force-based, so a closed hand squeezes with a bounded torque.
const HAND_GAINS: Gains = Gains {
    stiffness: 4.0,
    damping: 0.08,
    max_force: 3.0,
    model: MotorModel::ForceBased,
};
/// Wrist joints carry the palm and fingers: stiffer.
const WRIST_GAINS: Gains = Gains {
    stiffness: 60.0,
    damping: 1.5,
    max_force: 20.0,
    model: MotorModel::ForceBased,
};

/// Rated speed of the robot's servos (rad/s), 2 pi: every joint's velocity
/// saturates at it after each step. It is the UR5 wrist's rated 360 deg/s
/// (its larger joints are rated 180 deg/s, which the rate-limited targets
/// already respect); without it, jittering targets (DART noise, random
/// exploration) drive the motors far past any real servo and the physics
/// winds up (see docs/notes/joint-speeds.md).
pub const SERVO_SPEED_LIMIT: f32 = 2.0 * std::f32::consts::PI;

/// Armature of every hand joint (kg m^2).
const HAND_ARMATURE: f32 = 2e-4;

/// One movable joint of the multibody.
#[derive(Debug, Clone)]
pub struct SimJoint {
    /// Multibody link id whose joint this is.
    pub link: usize,
    /// Index of its generalised coordinate.
    pub dof: usize,
    /// Lower and upper limits (rad).
    pub limits: [f32; 2],
}

/// Handles and joint bookkeeping of the robot inside a [`PhysicsWorld`].
#[derive(Debug, Clone)]
pub struct RobotHandles {
    /// The multibody holding every link.
    pub multibody: MultibodyIndex,
    /// The 21 action joints, in action order.
    pub action: Vec<SimJoint>,
    /// The coupled joints: (joint, index of the leader in `action`, ratio).
    pub followers: Vec<(SimJoint, usize, f32)>,
    /// Rigid body of each URDF link that has one (fixed links are merged).
    pub link_bodies: HashMap<String, RigidBodyHandle>,
    /// Rigid bodies of the fingertip distal links (thumb, index, middle, ring, little).
    pub distal_bodies: [RigidBodyHandle; 5],
    /// Tip offset of each distal link along its z axis (m).
    pub tip_offsets: [f32; 5],
    /// The tool0 frame in the wrist_3_link body frame.
    pub tool0_in_wrist3: Pose,
}

/// Parses the URDF and inserts the robot into `world` at configuration `q`
/// (the 21 action joints; followers derived from their couplings).
pub fn insert_robot(
    world: &mut PhysicsWorld,
    urdf: &str,
    q: &[f32; ACTION_DIM],
) -> Result<RobotHandles, SimError> {
    let options = UrdfLoaderOptions {
        create_colliders_from_collision_shapes: true,
        create_colliders_from_visual_shapes: false,
        apply_imported_mass_props: true,
        enable_joint_collisions: false,
        make_roots_fixed: true,
        rigid_body_blueprint: RigidBodyBuilder::dynamic()
            .gravity_scale(0.0)
            .can_sleep(false),
        collider_blueprint: ColliderBuilder::default()
            .density(0.0)
            .friction(1.0)
            .collision_groups(InteractionGroups::new(
                ROBOT_GROUP,
                Group::ALL,
                InteractionTestMode::And,
            )),
        ..UrdfLoaderOptions::default()
    };
    let (urdf_robot, model) = UrdfRobot::from_str(urdf, options, Path::new("."))
        .map_err(|e| SimError::Urdf(format!("{e:#}")))?;
    // Remember which URDF joint/link each rapier joint/link came from before
    // the robot is consumed by the insertion.
    let joint_names: Vec<String> = urdf_robot
        .joints
        .iter()
        .map(|j| model.joints[j.source_urdf_joint_index()].name.clone())
        .collect();
    let link_names: Vec<String> = urdf_robot
        .links
        .iter()
        .map(|l| model.links[l.urdf_link_index].name.clone())
        .collect();
    let handles = urdf_robot.insert_using_multibody_joints(
        &mut world.bodies,
        &mut world.colliders,
        &mut world.multibody_joints,
        UrdfMultibodyOptions::DISABLE_SELF_CONTACTS,
    );
    let link_bodies: HashMap<String, RigidBodyHandle> = link_names
        .iter()
        .cloned()
        .zip(handles.links.iter().map(|l| l.body))
        .collect();

    // The multibody that holds the robot; a first forward-kinematics pass
    // settles its fixed root, which renumbers the generalised coordinates.
    let multibody = handles
        .links
        .iter()
        .find_map(|l| world.multibody_joints.rigid_body_link(l.body))
        .map(|l| l.multibody)
        .ok_or_else(|| SimError::Urdf("the URDF has no movable joint".into()))?;
    if let Some(mb) = world.multibody_joints.get_multibody_mut(multibody) {
        mb.forward_kinematics(&world.bodies, true);
    }
    let mut by_name: HashMap<&str, SimJoint> = HashMap::new();
    for (name, jh) in joint_names.iter().zip(&handles.joints) {
        let Some(h) = jh.joint else { continue };
        let Some((mb, link_id)) = world.multibody_joints.get(h) else {
            continue;
        };
        let link = mb
            .link(link_id)
            .ok_or_else(|| SimError::Urdf(format!("joint {name} has no multibody link")))?;
        if link.joint().ndofs() != 1 {
            continue; // fixed joints merged into the multibody
        }
        let lim = link
            .joint()
            .data
            .limits(JointAxis::AngX)
            .map(|l| [l.min, l.max]);
        by_name.insert(
            name.as_str(),
            SimJoint {
                link: link_id,
                dof: link.assembly_id(),
                limits: lim.unwrap_or([-f32::MAX, f32::MAX]),
            },
        );
    }
    let take = |name: &str| {
        by_name
            .get(name)
            .cloned()
            .ok_or_else(|| SimError::Urdf(format!("joint {name} missing from the URDF")))
    };
    let action = joints::action_joints()
        .map(take)
        .collect::<Result<Vec<_>, _>>()?;
    let mut followers = Vec::new();
    for c in COUPLINGS {
        let leader = joints::action_index(c.leader)
            .ok_or_else(|| SimError::Urdf(format!("{} is not an action joint", c.leader)))?;
        followers.push((take(c.follower)?, leader, c.ratio as f32));
    }
    let body = |name: &str| {
        link_bodies
            .get(name)
            .copied()
            .ok_or_else(|| SimError::Urdf(format!("link {name} missing from the URDF")))
    };
    let distal_bodies = [
        body("thumb_distal")?,
        body("index_distal")?,
        body("middle_distal")?,
        body("ring_distal")?,
        body("little_distal")?,
    ];
    let tip_offsets = ["thumb", "index", "middle", "ring", "little"].map(|f| {
        model
            .joints
            .iter()
            .find(|j| j.name == format!("{f}_tip_fixed_joint"))
            .map(|j| j.origin.xyz[2] as f32)
            .unwrap_or(0.0)
    });
    let tool0_in_wrist3 = model
        .joints
        .iter()
        .find(|j| j.child.link == "tool0")
        .map(|j| {
            let [x, y, z] = j.origin.xyz.0;
            let [r, p, yw] = j.origin.rpy.0;
            Pose::from_parts(
                Vector::new(x as f32, y as f32, z as f32),
                Rotation::from_euler(glamx::EulerRot::ZYX, yw as f32, p as f32, r as f32),
            )
        })
        .ok_or_else(|| SimError::Urdf("no joint carries tool0".into()))?;

    let handles = RobotHandles {
        multibody,
        action,
        followers,
        link_bodies,
        distal_bodies,
        tip_offsets,
        tool0_in_wrist3,
    };
    handles.configure(world, q)?;
    Ok(handles)
}

impl RobotHandles {
    /// Sets motors and couplings, and places every link at configuration `q`.
    fn configure(&self, world: &mut PhysicsWorld, q: &[f32; ACTION_DIM]) -> Result<(), SimError> {
        let mb = world
            .multibody_joints
            .get_multibody_mut(self.multibody)
            .ok_or_else(|| SimError::Urdf("robot multibody vanished".into()))?;
        let mut disp = vec![0.0; mb.ndofs()];
        for (i, j) in self.action.iter().enumerate() {
            disp[j.dof] = q[i];
        }
        for (j, leader, ratio) in &self.followers {
            disp[j.dof] = ratio * q[*leader];
        }
        mb.apply_displacements(&disp);
        // Reflected rotor inertia of the hand's geared servos: it keeps the
        // light finger links well conditioned under stiff motors.
        for j in &self.action[ARM_DOF..] {
            mb.armature_mut()[j.dof] = HAND_ARMATURE;
        }
        for (j, _, _) in &self.followers {
            mb.armature_mut()[j.dof] = HAND_ARMATURE;
        }
        for (i, j) in self.action.iter().enumerate() {
            let gains = if i < ARM_DOF {
                ARM_GAINS
            } else if i < ARM_DOF + 2 {
                WRIST_GAINS
            } else {
                HAND_GAINS
            };
            if let Some(link) = mb.link_mut(j.link) {
                let data = &mut link.joint.data;
                data.set_motor_model(JointAxis::AngX, gains.model);
                data.set_motor_position(JointAxis::AngX, q[i], gains.stiffness, gains.damping);
                data.set_motor_max_force(JointAxis::AngX, gains.max_force);
            }
        }
        for (j, leader, ratio) in &self.followers {
            let lead = &self.action[*leader];
            mb.add_dof_coupling(MultibodyDofCoupling {
                link1: lead.link,
                dof1: 0,
                axis1: 3,
                link2: j.link,
                dof2: 0,
                axis2: 3,
                coeff: *ratio,
                offset: 0.0,
            });
        }
        mb.forward_kinematics(&world.bodies, true);
        mb.update_rigid_bodies(&mut world.bodies, true);
        Ok(())
    }

    /// Sets the motor targets of the 21 action joints (already clamped) and
    /// their velocities `qd` (the target's rate of change: velocity feed-forward,
    /// so a moving target is followed without lag).
    pub fn set_targets(
        &self,
        world: &mut PhysicsWorld,
        q: &[f32; ACTION_DIM],
        qd: &[f32; ACTION_DIM],
    ) {
        let Some(mb) = world.multibody_joints.get_multibody_mut(self.multibody) else {
            return;
        };
        for (i, j) in self.action.iter().enumerate() {
            if let Some(link) = mb.link_mut(j.link) {
                let data = &mut link.joint.data;
                let (k, d) = data
                    .motor(JointAxis::AngX)
                    .map(|m| (m.stiffness, m.damping))
                    .unwrap_or((0.0, 0.0));
                data.set_motor(JointAxis::AngX, q[i], qd[i], k, d);
            }
        }
    }

    /// Saturates every joint of the robot at [`SERVO_SPEED_LIMIT`], as
    /// its servos do.
    pub fn saturate_speeds(&self, world: &mut PhysicsWorld) {
        let Some(mb) = world.multibody_joints.get_multibody_mut(self.multibody) else {
            return;
        };
        for v in mb.generalized_velocity_mut().iter_mut() {
            *v = v.clamp(-SERVO_SPEED_LIMIT, SERVO_SPEED_LIMIT);
        }
    }

    /// Positions and velocities of the 21 action joints.
    pub fn joint_state(&self, world: &PhysicsWorld) -> ([f32; ACTION_DIM], [f32; ACTION_DIM]) {
        let mut q = [0.0; ACTION_DIM];
        let mut v = [0.0; ACTION_DIM];
        if let Some(mb) = world.multibody_joints.get_multibody(self.multibody) {
            let vel = mb.generalized_velocity();
            for (i, j) in self.action.iter().enumerate() {
                if let Some(link) = mb.link(j.link) {
                    q[i] = link.joint().coords()[3];
                }
                v[i] = vel[j.dof];
            }
        }
        (q, v)
    }

    /// Positions and velocities of every generalised coordinate (for state snapshots).
    pub fn full_state(&self, world: &PhysicsWorld) -> (Vec<f32>, Vec<f32>) {
        let Some(mb) = world.multibody_joints.get_multibody(self.multibody) else {
            return (Vec::new(), Vec::new());
        };
        let mut q = vec![0.0; mb.ndofs()];
        for link in mb.links() {
            if link.joint().ndofs() == 1 {
                q[link.assembly_id()] = link.joint().coords()[3];
            }
        }
        (q, mb.generalized_velocity().iter().copied().collect())
    }

    /// Pose of tool0 in the world (= base_link) frame.
    pub fn tool0_pose(&self, world: &PhysicsWorld) -> Pose {
        self.link_bodies
            .get("wrist_3_link")
            .and_then(|h| world.bodies.get(*h))
            .map(|b| *b.position() * self.tool0_in_wrist3)
            .unwrap_or(Pose::IDENTITY)
    }

    /// World positions of the five fingertips (thumb first).
    pub fn fingertips(&self, world: &PhysicsWorld) -> [Vector; 5] {
        let mut out = [Vector::ZERO; 5];
        for (k, h) in self.distal_bodies.iter().enumerate() {
            if let Some(b) = world.bodies.get(*h) {
                out[k] = b
                    .position()
                    .transform_point(Vector::new(0.0, 0.0, self.tip_offsets[k]));
            }
        }
        out
    }
}
