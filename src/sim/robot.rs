//! The UR5 + Adapt Hand in rapier3d, built from the URDF: a kinematic arm
//! and five short finger multibodies.
//!
//! The arm and the wrist, base to palm, are kinematic position-based bodies
//! (the thesis' "kinematic model" of the stiff, position-controlled UR5):
//! every step each of them is sent to its pose by forward kinematics of the
//! rate-limited, limit-clamped joint targets, so rapier gives them the
//! velocities that move them there and the palm pushes the cube through real
//! contacts. Each finger and the thumb is its own multibody: a collider-less
//! mount at its root, which every step is placed on the palm and given the
//! palm's velocity, then the finger's joints with position motors. Within a
//! finger the DIP follows the PIP by a multibody DoF coupling (the URDF
//! `mimic` tag); the spread joints of the middle, ring and little fingers,
//! which sit in other multibodies than the index spread they follow, get
//! motors tracking the coupled target instead.
//! Hand links are gravity-compensated (as the real hand's controller is) and
//! never sleep, and robot links never collide with each other.

use std::collections::HashMap;
use std::path::Path;

use dexbridge_robot::joints::{self, ACTION_DIM, COUPLINGS};
use rapier3d::prelude::*;
use rapier3d_urdf::{UrdfLoaderOptions, UrdfRobot};

use super::SimError;

/// Collision group of the robot's colliders.
pub const ROBOT_GROUP: Group = Group::GROUP_1;

/// Action joints moved kinematically: the 6 arm joints and the 2 wrist
/// joints, the first entries of an action.
pub const KINEMATIC_DOF: usize = joints::ARM_DOF + 2;

/// Stiffness of the finger motors (N m/rad). They are force-based, so a
/// closed hand squeezes with a bounded torque.
const HAND_STIFFNESS: f32 = 4.0;
/// Damping of the finger motors (N m s/rad).
const HAND_DAMPING: f32 = 0.08;
/// Torque bound of the finger motors (N m).
const HAND_MAX_FORCE: f32 = 3.0;

/// Rated speed of the robot's servos (rad/s), 2 pi: every finger joint's
/// velocity saturates at it after each step. It is the UR5 wrist's rated
/// 360 deg/s; the kinematic arm and wrist move at the rate-limited targets'
/// speed, below it. Without it, jittering targets (DART noise, random
/// exploration) drive the finger motors far past any real servo and the
/// physics winds up (see docs/notes/joint-speeds.md).
pub const SERVO_SPEED_LIMIT: f32 = 2.0 * std::f32::consts::PI;

/// Armature of every hand joint (kg m^2).
const HAND_ARMATURE: f32 = 2e-4;

/// Mass of a finger mount (kg): the collider-less stand-in for the palm at
/// the root of a finger multibody. It is heavy, as the arm behind the palm
/// is, so the contact and motor reactions of one 10 ms step barely move it
/// (a 30 N squeeze moves it 0.15 mm) before the next step puts it back on
/// the palm.
const MOUNT_MASS: f32 = 10.0;
/// Principal inertia of a finger mount (kg m^2).
const MOUNT_INERTIA: f32 = 0.1;

/// Generalised coordinates of a mount's free root joint, before the finger's own.
const ROOT_DOF: usize = 6;

/// Where a joint's coordinate lives.
#[derive(Debug, Clone, Copy)]
enum JointAt {
    /// A kinematic arm or wrist joint: index into the kinematic coordinates.
    Kinematic(usize),
    /// A finger joint: multibody, link id and generalised coordinate index.
    Finger {
        multibody: MultibodyIndex,
        link: usize,
        dof: usize,
    },
}

/// One movable joint of the robot.
#[derive(Debug, Clone, Copy)]
pub struct SimJoint {
    at: JointAt,
    /// Lower and upper limits (rad).
    pub limits: [f32; 2],
}

/// One link of the kinematic chain, placed relative to an earlier one.
#[derive(Debug, Clone)]
struct KinematicLink {
    body: RigidBodyHandle,
    /// Index of the parent in [`RobotHandles::chain`].
    parent: usize,
    /// The joint frame in the parent body frame.
    frame1: Pose,
    /// The child body frame in the joint frame (the joint's frame2, inverted).
    frame2_inv: Pose,
    /// Kinematic coordinate rotating about the joint's x axis; `None` for a fixed joint.
    coordinate: Option<usize>,
}

/// A coupled joint: `q = ratio * q_leader`.
#[derive(Debug, Clone, Copy)]
struct Follower {
    joint: SimJoint,
    /// Index of the leader in the action.
    leader: usize,
    ratio: f32,
    /// In another multibody than its leader: a motor tracks the coupled
    /// target (otherwise a multibody DoF coupling holds it).
    motor: bool,
}

/// Handles and joint bookkeeping of the robot inside a [`PhysicsWorld`].
#[derive(Debug, Clone)]
pub struct RobotHandles {
    /// The kinematic links from the fixed base (entry 0) to the palm, parents first.
    chain: Vec<KinematicLink>,
    /// Positions of the kinematic joints (rad): their latest targets.
    kinematic_q: [f32; KINEMATIC_DOF],
    /// Velocities of the kinematic joints (rad/s): their targets' rate of change.
    kinematic_qd: [f32; KINEMATIC_DOF],
    /// The five finger multibodies, in URDF order (index, middle, ring, little, thumb).
    fingers: Vec<MultibodyIndex>,
    /// The 21 action joints, in action order.
    action: Vec<SimJoint>,
    /// The coupled joints.
    followers: Vec<Follower>,
    /// Rigid body of each URDF link that has one (empty fixed links are merged).
    pub link_bodies: HashMap<String, RigidBodyHandle>,
    /// Rigid bodies of the fingertip distal links (thumb, index, middle, ring, little).
    pub distal_bodies: [RigidBodyHandle; 5],
    /// Tip offset of each distal link along its z axis (m).
    pub tip_offsets: [f32; 5],
    /// The tool0 frame in the wrist_3_link body frame.
    pub tool0_in_wrist3: Pose,
}

/// The robot description parsed once: rapier's bodies, colliders and joints
/// at the zero configuration, and the URDF they came from.
#[derive(Debug, Clone)]
pub struct RobotModel {
    urdf_robot: UrdfRobot,
    model: rapier3d_urdf::urdf_rs::Robot,
}

impl RobotModel {
    /// Parses `urdf` into rapier bodies, colliders and joints.
    pub fn parse(urdf: &str) -> Result<Self, SimError> {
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
                    Group::ALL.difference(ROBOT_GROUP),
                    InteractionTestMode::And,
                )),
            ..UrdfLoaderOptions::default()
        };
        let (urdf_robot, model) = UrdfRobot::from_str(urdf, options, Path::new("."))
            .map_err(|e| SimError::Urdf(format!("{e:#}")))?;
        Ok(RobotModel { urdf_robot, model })
    }
}

/// Inserts the robot of `robot_model` into `world` at configuration `q`
/// (the 21 action joints; followers derived from their couplings).
pub fn insert_robot(
    world: &mut PhysicsWorld,
    robot_model: &RobotModel,
    q: &[f32; ACTION_DIM],
) -> Result<RobotHandles, SimError> {
    let RobotModel { urdf_robot, model } = robot_model;
    let link_names: Vec<String> = urdf_robot
        .links
        .iter()
        .map(|l| model.links[l.urdf_link_index].name.clone())
        .collect();
    let link_index = |name: &str| {
        link_names
            .iter()
            .position(|n| n == name)
            .ok_or_else(|| SimError::Urdf(format!("link {name} missing from the URDF")))
    };
    // The joint that carries each link, by the link's index.
    let mut parent_joint: Vec<Option<usize>> = vec![None; urdf_robot.links.len()];
    for (j, joint) in urdf_robot.joints.iter().enumerate() {
        parent_joint[joint.link2] = Some(j);
    }
    // The kinematic links: the palm and everything between it and the base.
    let palm = link_index("palm")?;
    let mut kinematic_path = vec![palm];
    while let Some(j) = parent_joint[*kinematic_path.last().unwrap_or(&palm)] {
        kinematic_path.push(urdf_robot.joints[j].link1);
    }
    kinematic_path.reverse();
    let is_kinematic = |l: usize| kinematic_path.contains(&l);

    // Insert every body: the base stays fixed, the chain becomes kinematic.
    let mut bodies = Vec::with_capacity(urdf_robot.links.len());
    for (l, link) in urdf_robot.links.iter().enumerate() {
        let mut body = link.body.clone();
        if is_kinematic(l) && parent_joint[l].is_some() {
            body.set_body_type(RigidBodyType::KinematicPositionBased, false);
        }
        let h = world.bodies.insert(body);
        for c in &link.colliders {
            world
                .colliders
                .insert_with_parent(c.collider.clone(), h, &mut world.bodies);
        }
        bodies.push(h);
    }
    let link_bodies: HashMap<String, RigidBodyHandle> = link_names
        .iter()
        .cloned()
        .zip(bodies.iter().copied())
        .collect();

    let joint_name = |j: usize| {
        model.joints[urdf_robot.joints[j].source_urdf_joint_index()]
            .name
            .as_str()
    };
    let is_revolute = |j: usize| {
        !urdf_robot.joints[j]
            .joint
            .locked_axes
            .contains(JointAxesMask::ANG_X)
    };
    let limits_of = |j: usize| {
        urdf_robot.joints[j]
            .joint
            .limits(JointAxis::AngX)
            .map(|l| [l.min, l.max])
            .unwrap_or([-f32::MAX, f32::MAX])
    };

    // The kinematic chain, base first.
    let mut by_name: HashMap<String, SimJoint> = HashMap::new();
    let mut chain = vec![KinematicLink {
        body: bodies[kinematic_path[0]],
        parent: 0,
        frame1: Pose::IDENTITY,
        frame2_inv: Pose::IDENTITY,
        coordinate: None,
    }];
    for (k, &l) in kinematic_path.iter().enumerate().skip(1) {
        let j = parent_joint[l].ok_or_else(|| SimError::Urdf("broken kinematic chain".into()))?;
        let data = &urdf_robot.joints[j].joint;
        let coordinate = if is_revolute(j) {
            let name = joint_name(j);
            let i = joints::action_index(name)
                .filter(|i| *i < KINEMATIC_DOF)
                .ok_or_else(|| {
                    SimError::Urdf(format!(
                        "{name} is between base and palm but not an arm or wrist joint"
                    ))
                })?;
            by_name.insert(
                name.to_string(),
                SimJoint {
                    at: JointAt::Kinematic(i),
                    limits: limits_of(j),
                },
            );
            Some(i)
        } else {
            None
        };
        chain.push(KinematicLink {
            body: bodies[l],
            parent: k - 1,
            frame1: data.local_frame1,
            frame2_inv: data.local_frame2.inverse(),
            coordinate,
        });
    }

    // The hand: a multibody per joint leaving the palm, rooted on a mount.
    let mut mounts = Vec::new();
    let mut finger_joints = Vec::new();
    for (j, joint) in urdf_robot.joints.iter().enumerate() {
        if is_kinematic(joint.link2) {
            continue;
        }
        let parent = if joint.link1 == palm {
            let palm_pose = *world.bodies[bodies[palm]].position();
            let mount = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .pose(palm_pose)
                    .gravity_scale(0.0)
                    .can_sleep(false)
                    .additional_mass_properties(MassProperties::new(
                        Vector::ZERO,
                        MOUNT_MASS,
                        Vector::splat(MOUNT_INERTIA),
                    )),
            );
            mounts.push(mount);
            mount
        } else {
            bodies[joint.link1]
        };
        world
            .multibody_joints
            .insert(parent, bodies[joint.link2], joint.joint, true)
            .ok_or_else(|| SimError::Urdf(format!("joint {} closes a loop", joint_name(j))))?;
        if is_revolute(j) {
            finger_joints.push((joint_name(j).to_string(), bodies[joint.link2], limits_of(j)));
        }
    }
    // Multibody indices and coordinate indices settle once every finger is whole.
    let multibody_of = |body: RigidBodyHandle| {
        world
            .multibody_joints
            .rigid_body_link(body)
            .copied()
            .ok_or_else(|| SimError::Urdf("a finger link is in no multibody".into()))
    };
    let fingers = mounts
        .iter()
        .map(|m| multibody_of(*m).map(|l| l.multibody))
        .collect::<Result<Vec<_>, _>>()?;
    for (name, body, limits) in finger_joints {
        let link = multibody_of(body)?;
        let dof = world
            .multibody_joints
            .get_multibody(link.multibody)
            .and_then(|mb| mb.link(link.id))
            .map(|l| l.assembly_id())
            .ok_or_else(|| SimError::Urdf(format!("joint {name} has no multibody link")))?;
        by_name.insert(
            name,
            SimJoint {
                at: JointAt::Finger {
                    multibody: link.multibody,
                    link: link.id,
                    dof,
                },
                limits,
            },
        );
    }
    let take = |name: &str| {
        by_name
            .get(name)
            .copied()
            .ok_or_else(|| SimError::Urdf(format!("joint {name} missing from the URDF")))
    };
    let action = joints::action_joints()
        .map(take)
        .collect::<Result<Vec<_>, _>>()?;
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
    let mut couplings = Vec::new();
    let mut followers = Vec::new();
    for c in COUPLINGS {
        let leader = joints::action_index(c.leader)
            .ok_or_else(|| SimError::Urdf(format!("{} is not an action joint", c.leader)))?;
        let joint = take(c.follower)?;
        let mut motor = false;
        match (action[leader].at, joint.at) {
            (
                JointAt::Finger {
                    multibody: m1,
                    link: link1,
                    ..
                },
                JointAt::Finger {
                    multibody: m2,
                    link: link2,
                    ..
                },
            ) if m1 == m2 => couplings.push((
                m1,
                MultibodyDofCoupling {
                    link1,
                    dof1: 0,
                    axis1: 3,
                    link2,
                    dof2: 0,
                    axis2: 3,
                    coeff: c.ratio as f32,
                    offset: 0.0,
                },
            )),
            _ => motor = true,
        }
        followers.push(Follower {
            joint,
            leader,
            ratio: c.ratio as f32,
            motor,
        });
    }
    for (m, coupling) in couplings {
        if let Some(mb) = world.multibody_joints.get_multibody_mut(m) {
            mb.add_dof_coupling(coupling);
        }
    }

    let mut kinematic_q = [0.0; KINEMATIC_DOF];
    kinematic_q.copy_from_slice(&q[..KINEMATIC_DOF]);
    let handles = RobotHandles {
        chain,
        kinematic_q,
        kinematic_qd: [0.0; KINEMATIC_DOF],
        fingers,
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
    /// Places every link at configuration `q`, and sets the finger motors and armatures.
    fn configure(&self, world: &mut PhysicsWorld, q: &[f32; ACTION_DIM]) -> Result<(), SimError> {
        let poses = self.chain_poses(world);
        for (link, pose) in self.chain.iter().zip(&poses).skip(1) {
            if let Some(b) = world.bodies.get_mut(link.body) {
                b.set_position(*pose, true);
            }
        }
        let palm_pose = poses.last().copied().unwrap_or(Pose::IDENTITY);
        // The finger joints' coordinates, leaders and followers alike.
        let mut finger_q: Vec<(SimJoint, f32, bool)> = Vec::new();
        for (i, j) in self.action.iter().enumerate() {
            finger_q.push((*j, q[i], true));
        }
        for f in &self.followers {
            finger_q.push((f.joint, f.ratio * q[f.leader], f.motor));
        }
        for &m in &self.fingers {
            let mb = world
                .multibody_joints
                .get_multibody_mut(m)
                .ok_or_else(|| SimError::Urdf("a finger multibody vanished".into()))?;
            let root = mb.root().rigid_body_handle();
            if let Some(b) = world.bodies.get_mut(root) {
                b.set_position(palm_pose, true);
            }
            let mut disp = vec![0.0; mb.ndofs()];
            for (j, v, _) in &finger_q {
                if let JointAt::Finger { multibody, dof, .. } = j.at {
                    if multibody == m {
                        disp[dof] = *v;
                    }
                }
            }
            mb.apply_displacements(&disp);
            for d in ROOT_DOF..mb.ndofs() {
                mb.armature_mut()[d] = HAND_ARMATURE;
            }
        }
        for (j, v, _) in finger_q.into_iter().filter(|f| f.2) {
            if let Some(data) = finger_joint_data(world, j) {
                data.set_motor_model(JointAxis::AngX, MotorModel::ForceBased);
                data.set_motor_position(JointAxis::AngX, v, HAND_STIFFNESS, HAND_DAMPING);
                data.set_motor_max_force(JointAxis::AngX, HAND_MAX_FORCE);
            }
        }
        for &m in &self.fingers {
            if let Some(mb) = world.multibody_joints.get_multibody_mut(m) {
                mb.forward_kinematics(&world.bodies, true);
                mb.update_rigid_bodies(&mut world.bodies, true);
            }
        }
        Ok(())
    }

    /// World poses of the kinematic chain's links at the current kinematic coordinates.
    fn chain_poses(&self, world: &PhysicsWorld) -> Vec<Pose> {
        let mut poses = Vec::with_capacity(self.chain.len());
        let base = world
            .bodies
            .get(self.chain[0].body)
            .map(|b| *b.position())
            .unwrap_or(Pose::IDENTITY);
        poses.push(base);
        for link in &self.chain[1..] {
            let rot = link
                .coordinate
                .map(|i| Pose::from_rotation(Rotation::from_rotation_x(self.kinematic_q[i])))
                .unwrap_or(Pose::IDENTITY);
            poses.push(poses[link.parent] * link.frame1 * rot * link.frame2_inv);
        }
        poses
    }

    /// Sets the 21 action joints' targets `q` (already clamped) and their
    /// velocities `qd` (the targets' rate of change). The kinematic arm and
    /// wrist are sent to the poses of `q` by the end of the next step; the
    /// finger motors track `q` with `qd` as velocity feed-forward, so a moving
    /// target is followed without lag.
    pub fn set_targets(
        &mut self,
        world: &mut PhysicsWorld,
        q: &[f32; ACTION_DIM],
        qd: &[f32; ACTION_DIM],
    ) {
        self.kinematic_q.copy_from_slice(&q[..KINEMATIC_DOF]);
        self.kinematic_qd.copy_from_slice(&qd[..KINEMATIC_DOF]);
        let palm_now = self
            .chain
            .last()
            .and_then(|l| world.bodies.get(l.body))
            .map(|b| *b.position());
        let poses = self.chain_poses(world);
        for (link, pose) in self.chain.iter().zip(&poses).skip(1) {
            if let Some(b) = world.bodies.get_mut(link.body) {
                b.set_next_kinematic_position(*pose);
            }
        }
        // The mounts start the step on the palm, moving as it will.
        if let (Some(now), Some(next)) = (palm_now, poses.last().copied()) {
            let dt = world.integration_parameters.dt;
            let (axis, mut angle) = (next.rotation * now.rotation.inverse()).to_axis_angle();
            if angle > std::f32::consts::PI {
                angle -= 2.0 * std::f32::consts::PI;
            }
            let angvel = axis * (angle / dt);
            let linvel = (next.translation - now.translation) / dt;
            for &m in &self.fingers {
                let Some(mb) = world.multibody_joints.get_multibody_mut(m) else {
                    continue;
                };
                let root = mb.root().rigid_body_handle();
                let mut v = mb.generalized_velocity_mut();
                for k in 0..3 {
                    v[k] = linvel[k];
                    v[3 + k] = angvel[k];
                }
                if let Some(b) = world.bodies.get_mut(root) {
                    b.set_position(now, false);
                }
            }
        }
        let targets = self
            .action
            .iter()
            .enumerate()
            .map(|(i, j)| (*j, q[i], qd[i]))
            .chain(
                self.followers
                    .iter()
                    .filter(|f| f.motor)
                    .map(|f| (f.joint, f.ratio * q[f.leader], f.ratio * qd[f.leader])),
            );
        for (j, target, vel) in targets {
            if let Some(data) = finger_joint_data(world, j) {
                data.set_motor(JointAxis::AngX, target, vel, HAND_STIFFNESS, HAND_DAMPING);
            }
        }
    }

    /// Limits of the 21 action joints (rad), in action order.
    pub fn action_limits(&self) -> [[f32; 2]; ACTION_DIM] {
        let mut out = [[0.0; 2]; ACTION_DIM];
        for (l, j) in out.iter_mut().zip(&self.action) {
            *l = j.limits;
        }
        out
    }

    /// Saturates every finger joint at [`SERVO_SPEED_LIMIT`], as its servos do.
    pub fn saturate_speeds(&self, world: &mut PhysicsWorld) {
        for &m in &self.fingers {
            if let Some(mb) = world.multibody_joints.get_multibody_mut(m) {
                for v in mb.generalized_velocity_mut().iter_mut().skip(ROOT_DOF) {
                    *v = v.clamp(-SERVO_SPEED_LIMIT, SERVO_SPEED_LIMIT);
                }
            }
        }
    }

    /// Position (rad) and velocity (rad/s) of one joint; a kinematic joint's
    /// are its target's.
    fn coordinate(&self, world: &PhysicsWorld, j: &SimJoint) -> (f32, f32) {
        match j.at {
            JointAt::Kinematic(i) => (self.kinematic_q[i], self.kinematic_qd[i]),
            JointAt::Finger {
                multibody,
                link,
                dof,
            } => world
                .multibody_joints
                .get_multibody(multibody)
                .and_then(|mb| {
                    let q = mb.link(link)?.joint().coords()[3];
                    Some((q, *mb.generalized_velocity().get(dof)?))
                })
                .unwrap_or((0.0, 0.0)),
        }
    }

    /// Positions and velocities of the 21 action joints.
    pub fn joint_state(&self, world: &PhysicsWorld) -> ([f32; ACTION_DIM], [f32; ACTION_DIM]) {
        let mut q = [0.0; ACTION_DIM];
        let mut v = [0.0; ACTION_DIM];
        for (i, j) in self.action.iter().enumerate() {
            (q[i], v[i]) = self.coordinate(world, j);
        }
        (q, v)
    }

    /// Positions and velocities of every robot joint (for state snapshots):
    /// the kinematic arm and wrist joints, then each finger's joints in
    /// multibody order.
    pub fn full_state(&self, world: &PhysicsWorld) -> (Vec<f32>, Vec<f32>) {
        let mut q: Vec<f32> = self.kinematic_q.to_vec();
        let mut v: Vec<f32> = self.kinematic_qd.to_vec();
        for &m in &self.fingers {
            let Some(mb) = world.multibody_joints.get_multibody(m) else {
                continue;
            };
            let vel = mb.generalized_velocity();
            for link in mb.links().skip(1) {
                if link.joint().ndofs() == 1 {
                    q.push(link.joint().coords()[3]);
                    v.push(vel[link.assembly_id()]);
                }
            }
        }
        (q, v)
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

/// The joint data of finger joint `j`; `None` for a kinematic joint.
fn finger_joint_data(world: &mut PhysicsWorld, j: SimJoint) -> Option<&mut GenericJoint> {
    let JointAt::Finger {
        multibody, link, ..
    } = j.at
    else {
        return None;
    };
    let mb = world.multibody_joints.get_multibody_mut(multibody)?;
    Some(&mut mb.link_mut(link)?.joint.data)
}
