//! A robot of the joint tables in rapier3d, built from its URDF: a
//! kinematic arm and one short multibody per finger (the UR5 or the Panda,
//! with the Adapt Hand or the Franka Hand).
//!
//! The arm (and the Adapt Hand's wrist), base to the hand's root link
//! ([`RobotTable::hand_root`]: the palm, or the Franka Hand's body), are
//! kinematic position-based bodies (the thesis' "kinematic model" of a
//! stiff, position-controlled arm): every step each of them is sent to its
//! pose by forward kinematics of the rate-limited, limit-clamped joint
//! targets, so rapier gives them the velocities that move them there and the
//! hand pushes the cube through real contacts. Each finger, the thumb and
//! each gripper jaw is its own multibody: a collider-less mount at its root,
//! which every step is placed on the hand root and given its velocity, then
//! the finger's revolute or prismatic joints with position motors. Within a
//! finger the DIP follows the PIP by a multibody DoF coupling (the URDF
//! `mimic` tag); followers in another multibody than their leader (the
//! spread joints of the middle, ring and little fingers, the second gripper
//! jaw) get motors tracking the coupled target instead.
//! Hand links are gravity-compensated (as the real hands' controllers are)
//! and never sleep, and robot links never collide with each other.

use std::collections::HashMap;
use std::path::Path;

use dexbridge_robot::joints::RobotTable;
use rapier3d::prelude::*;
use rapier3d_urdf::{UrdfLoaderOptions, UrdfRobot};

use super::SimError;

/// Collision group of the robot's colliders.
pub const ROBOT_GROUP: Group = Group::GROUP_1;

/// Stiffness of the revolute finger motors (N m/rad). They are force-based,
/// so a closed hand squeezes with a bounded torque.
const HAND_STIFFNESS: f32 = 4.0;
/// Damping of the revolute finger motors (N m s/rad).
const HAND_DAMPING: f32 = 0.08;
/// Torque bound of the revolute finger motors (N m).
const HAND_MAX_FORCE: f32 = 3.0;

/// Stiffness of a gripper jaw's motor (N/m).
const JAW_STIFFNESS: f32 = 2000.0;
/// Damping of a gripper jaw's motor (N s/m).
const JAW_DAMPING: f32 = 20.0;
/// Force bound of a gripper jaw's motor (N). Below the Franka Hand's 70 N:
/// against a 0.1 kg cube, a harder squeeze only pushes the jaws deeper into
/// it through rapier's contacts (35 N: 13 mm; 10 N: 3 mm), and 10 N per jaw
/// holds it with a 10x margin at friction 1.
const JAW_MAX_FORCE: f32 = 10.0;
/// Rated speed of a gripper jaw (m/s): half the Franka Hand's URDF limit,
/// so a closing jaw does not pass through a cube's face in one step.
const JAW_SPEED_LIMIT: f32 = 0.1;
/// Armature of a gripper jaw's joint (kg).
const JAW_ARMATURE: f32 = 0.05;

/// Rated speed of the robot's servos (rad/s), 2 pi: every revolute finger
/// joint's velocity saturates at it after each step. It is the UR5 wrist's
/// rated 360 deg/s; the kinematic arm and wrist move at the rate-limited
/// targets' speed, below it. Without it, jittering targets (DART noise,
/// random exploration) drive the finger motors far past any real servo and
/// the physics winds up (see docs/notes/joint-speeds.md).
pub const SERVO_SPEED_LIMIT: f32 = 2.0 * std::f32::consts::PI;

/// Armature of every revolute hand joint (kg m^2).
const HAND_ARMATURE: f32 = 2e-4;

/// Mass of a finger mount (kg): the collider-less stand-in for the hand root
/// at the root of a finger multibody. It is heavy, as the arm behind the
/// hand is, so the contact and motor reactions of one 10 ms step barely move
/// it (a 30 N squeeze moves it 0.15 mm) before the next step puts it back.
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
    /// A finger joint: multibody, link id, generalised coordinate index and
    /// its free axis (`AngX` revolute, `LinX` prismatic).
    Finger {
        multibody: MultibodyIndex,
        link: usize,
        dof: usize,
        axis: JointAxis,
    },
}

/// One movable joint of the robot.
#[derive(Debug, Clone, Copy)]
pub struct SimJoint {
    at: JointAt,
    /// Lower and upper limits (rad, or m for a prismatic joint).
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

/// A frame fixed to a rigid body: a URDF link without a body of its own
/// (rapier's loader squeezes empty fixed links away), or one with.
#[derive(Debug, Clone, Copy)]
struct Frame {
    body: RigidBodyHandle,
    /// The frame in the body's frame.
    offset: Pose,
}

/// Handles and joint bookkeeping of the robot inside a [`PhysicsWorld`].
#[derive(Debug, Clone)]
pub struct RobotHandles {
    /// The robot's joint layout.
    table: &'static RobotTable,
    /// The kinematic links from the fixed base (entry 0) to the hand root, parents first.
    chain: Vec<KinematicLink>,
    /// Positions of the kinematic joints (rad): their latest targets.
    kinematic_q: Vec<f32>,
    /// Velocities of the kinematic joints (rad/s): their targets' rate of change.
    kinematic_qd: Vec<f32>,
    /// The finger multibodies, in URDF order, each with the speed limit of
    /// every generalised coordinate after its mount's (rad/s or m/s).
    fingers: Vec<(MultibodyIndex, Vec<f32>)>,
    /// The action joints, in action order.
    action: Vec<SimJoint>,
    /// The coupled joints.
    followers: Vec<Follower>,
    /// Rigid body of each URDF link that has one (empty fixed links are merged).
    pub link_bodies: HashMap<String, RigidBodyHandle>,
    /// The fingertip frames, in [`RobotTable::fingertips`] order (none for a gripper).
    tips: Vec<Frame>,
    /// The arm's flange frame ([`RobotTable::flange`]).
    flange: Frame,
    /// The gripper's tool centre point ([`RobotTable::tcp`]).
    tcp: Option<Frame>,
}

/// The robot description parsed once: rapier's bodies, colliders and joints
/// at the zero configuration, and the URDF they came from.
#[derive(Debug, Clone)]
pub struct RobotModel {
    table: &'static RobotTable,
    urdf_robot: UrdfRobot,
    model: rapier3d_urdf::urdf_rs::Robot,
}

impl RobotModel {
    /// Parses `urdf`, the description of `table`'s robot, into rapier
    /// bodies, colliders and joints.
    pub fn parse(table: &'static RobotTable, urdf: &str) -> Result<Self, SimError> {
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
        Ok(RobotModel {
            table,
            urdf_robot,
            model,
        })
    }

    /// The compiled-in URDF of `table`'s robot, parsed.
    pub fn embedded(table: &'static RobotTable) -> Result<Self, SimError> {
        let urdf = dexbridge_robot::kinematics::embedded_urdf(table)
            .ok_or_else(|| SimError::Urdf(format!("no URDF is compiled in for {}", table.name)))?;
        Self::parse(table, urdf)
    }
}

/// The free axis of a one-DoF joint (`None` for a fixed one).
fn free_axis(joint: &GenericJoint) -> Option<JointAxis> {
    if !joint.locked_axes.contains(JointAxesMask::ANG_X) {
        Some(JointAxis::AngX)
    } else if !joint.locked_axes.contains(JointAxesMask::LIN_X) {
        Some(JointAxis::LinX)
    } else {
        None
    }
}

/// Index of `axis` among a multibody joint's six coordinates.
fn coordinate_index(axis: JointAxis) -> usize {
    match axis {
        JointAxis::LinX => 0,
        _ => 3,
    }
}

/// The frame of URDF link `name` on the nearest rigid body: the link's own,
/// or an ancestor's across fixed joints.
fn frame_of(
    model: &rapier3d_urdf::urdf_rs::Robot,
    link_bodies: &HashMap<String, RigidBodyHandle>,
    name: &str,
) -> Result<Frame, SimError> {
    let mut link = name;
    let mut offset = Pose::IDENTITY;
    loop {
        if let Some(body) = link_bodies.get(link) {
            return Ok(Frame {
                body: *body,
                offset,
            });
        }
        let joint = model
            .joints
            .iter()
            .find(|j| j.child.link == link)
            .ok_or_else(|| SimError::Urdf(format!("link {name} missing from the URDF")))?;
        if joint.joint_type != rapier3d_urdf::urdf_rs::JointType::Fixed {
            return Err(SimError::Urdf(format!(
                "link {name} has no body and moves on joint {}",
                joint.name
            )));
        }
        let [x, y, z] = joint.origin.xyz.0;
        let [r, p, yw] = joint.origin.rpy.0;
        let origin = Pose::from_parts(
            Vector::new(x as f32, y as f32, z as f32),
            Rotation::from_euler(glamx::EulerRot::ZYX, yw as f32, p as f32, r as f32),
        );
        offset = origin * offset;
        link = joint.parent.link.as_str();
    }
}

/// Inserts the robot of `robot_model` into `world` at configuration `q`
/// (the action joints; followers derived from their couplings).
pub fn insert_robot(
    world: &mut PhysicsWorld,
    robot_model: &RobotModel,
    q: &[f32],
) -> Result<RobotHandles, SimError> {
    let RobotModel {
        table,
        urdf_robot,
        model,
    } = robot_model;
    let table: &'static RobotTable = table;
    if q.len() != table.action_dim() {
        return Err(SimError::ActionLength {
            got: q.len(),
            expected: table.action_dim(),
        });
    }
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
    // The kinematic links: the hand root and everything between it and the base.
    let root = link_index(table.hand_root)?;
    let mut kinematic_path = vec![root];
    while let Some(j) = parent_joint[*kinematic_path.last().unwrap_or(&root)] {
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
    let limits_of = |j: usize, axis: JointAxis| {
        urdf_robot.joints[j]
            .joint
            .limits(axis)
            .map(|l| [l.min, l.max])
            .unwrap_or([-f32::MAX, f32::MAX])
    };

    // The kinematic chain, base first; its joints lead the action.
    let kinematic_dof = kinematic_path
        .iter()
        .filter_map(|&l| parent_joint[l])
        .filter(|&j| free_axis(&urdf_robot.joints[j].joint).is_some())
        .count();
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
        let coordinate = match free_axis(data) {
            Some(JointAxis::AngX) => {
                let name = joint_name(j);
                let i = table
                    .action_index(name)
                    .filter(|i| *i < kinematic_dof)
                    .ok_or_else(|| {
                        SimError::Urdf(format!(
                            "{name} is between base and {} but not among the first {kinematic_dof} action joints",
                            table.hand_root
                        ))
                    })?;
                by_name.insert(
                    name.to_string(),
                    SimJoint {
                        at: JointAt::Kinematic(i),
                        limits: limits_of(j, JointAxis::AngX),
                    },
                );
                Some(i)
            }
            Some(_) => {
                return Err(SimError::Urdf(format!(
                    "{} is between base and {} but not revolute",
                    joint_name(j),
                    table.hand_root
                )))
            }
            None => None,
        };
        chain.push(KinematicLink {
            body: bodies[l],
            parent: k - 1,
            frame1: data.local_frame1,
            frame2_inv: data.local_frame2.inverse(),
            coordinate,
        });
    }

    // The hand: a multibody per joint leaving the hand root, on a mount.
    let mut mounts = Vec::new();
    let mut finger_joints = Vec::new();
    for (j, joint) in urdf_robot.joints.iter().enumerate() {
        if is_kinematic(joint.link2) {
            continue;
        }
        let parent = if joint.link1 == root {
            let root_pose = *world.bodies[bodies[root]].position();
            let mount = world.bodies.insert(
                RigidBodyBuilder::dynamic()
                    .pose(root_pose)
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
        if let Some(axis) = free_axis(&joint.joint) {
            finger_joints.push((
                joint_name(j).to_string(),
                bodies[joint.link2],
                axis,
                limits_of(j, axis),
            ));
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
    let mut fingers = Vec::with_capacity(mounts.len());
    for m in &mounts {
        let index = multibody_of(*m)?.multibody;
        let mb = world
            .multibody_joints
            .get_multibody(index)
            .ok_or_else(|| SimError::Urdf("a finger multibody vanished".into()))?;
        let mut speeds = vec![SERVO_SPEED_LIMIT; mb.ndofs().saturating_sub(ROOT_DOF)];
        for link in mb.links().skip(1) {
            if free_axis(&link.joint().data) == Some(JointAxis::LinX) {
                if let Some(s) = speeds.get_mut(link.assembly_id().wrapping_sub(ROOT_DOF)) {
                    *s = JAW_SPEED_LIMIT;
                }
            }
        }
        fingers.push((index, speeds));
    }
    for (name, body, axis, limits) in finger_joints {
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
                    axis,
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
    let action = table
        .action_joints()
        .map(take)
        .collect::<Result<Vec<_>, _>>()?;
    let tips = table
        .fingertips
        .iter()
        .map(|t| frame_of(model, &link_bodies, t))
        .collect::<Result<Vec<_>, _>>()?;
    let flange = frame_of(model, &link_bodies, table.flange)?;
    let tcp = table
        .tcp
        .map(|t| frame_of(model, &link_bodies, t))
        .transpose()?;
    let mut couplings = Vec::new();
    let mut followers = Vec::new();
    for c in table.couplings {
        let leader = table
            .action_index(c.leader)
            .ok_or_else(|| SimError::Urdf(format!("{} is not an action joint", c.leader)))?;
        let joint = take(c.follower)?;
        let mut motor = false;
        match (action[leader].at, joint.at) {
            (
                JointAt::Finger {
                    multibody: m1,
                    link: link1,
                    axis: a1,
                    ..
                },
                JointAt::Finger {
                    multibody: m2,
                    link: link2,
                    axis: a2,
                    ..
                },
            ) if m1 == m2 => couplings.push((
                m1,
                MultibodyDofCoupling {
                    link1,
                    dof1: 0,
                    axis1: coordinate_index(a1),
                    link2,
                    dof2: 0,
                    axis2: coordinate_index(a2),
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

    let handles = RobotHandles {
        table,
        chain,
        kinematic_q: q[..kinematic_dof].to_vec(),
        kinematic_qd: vec![0.0; kinematic_dof],
        fingers,
        action,
        followers,
        link_bodies,
        tips,
        flange,
        tcp,
    };
    handles.configure(world, q)?;
    Ok(handles)
}

/// The motor gains of a finger joint moving along `axis`: stiffness,
/// damping, force bound and armature.
fn motor_gains(axis: JointAxis) -> (f32, f32, f32, f32) {
    match axis {
        JointAxis::LinX => (JAW_STIFFNESS, JAW_DAMPING, JAW_MAX_FORCE, JAW_ARMATURE),
        _ => (HAND_STIFFNESS, HAND_DAMPING, HAND_MAX_FORCE, HAND_ARMATURE),
    }
}

impl RobotHandles {
    /// Places every link at configuration `q`, and sets the finger motors and armatures.
    fn configure(&self, world: &mut PhysicsWorld, q: &[f32]) -> Result<(), SimError> {
        let poses = self.chain_poses(world);
        for (link, pose) in self.chain.iter().zip(&poses).skip(1) {
            if let Some(b) = world.bodies.get_mut(link.body) {
                b.set_position(*pose, true);
            }
        }
        let root_pose = poses.last().copied().unwrap_or(Pose::IDENTITY);
        // The finger joints' coordinates, leaders and followers alike.
        let mut finger_q: Vec<(SimJoint, f32, bool)> = Vec::new();
        for (i, j) in self.action.iter().enumerate() {
            finger_q.push((*j, q[i], true));
        }
        for f in &self.followers {
            finger_q.push((f.joint, f.ratio * q[f.leader], f.motor));
        }
        for (m, _) in &self.fingers {
            let mb = world
                .multibody_joints
                .get_multibody_mut(*m)
                .ok_or_else(|| SimError::Urdf("a finger multibody vanished".into()))?;
            let root = mb.root().rigid_body_handle();
            if let Some(b) = world.bodies.get_mut(root) {
                b.set_position(root_pose, true);
            }
            let mut disp = vec![0.0; mb.ndofs()];
            for d in ROOT_DOF..mb.ndofs() {
                mb.armature_mut()[d] = HAND_ARMATURE;
            }
            for (j, v, _) in &finger_q {
                if let JointAt::Finger {
                    multibody,
                    dof,
                    axis,
                    ..
                } = j.at
                {
                    if multibody == *m {
                        disp[dof] = *v;
                        mb.armature_mut()[dof] = motor_gains(axis).3;
                    }
                }
            }
            mb.apply_displacements(&disp);
        }
        for (j, v, _) in finger_q.into_iter().filter(|f| f.2) {
            if let Some((data, axis)) = finger_joint_data(world, j) {
                let (stiffness, damping, max_force, _) = motor_gains(axis);
                data.set_motor_model(axis, MotorModel::ForceBased);
                data.set_motor_position(axis, v, stiffness, damping);
                data.set_motor_max_force(axis, max_force);
            }
        }
        for (m, _) in &self.fingers {
            if let Some(mb) = world.multibody_joints.get_multibody_mut(*m) {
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

    /// Sets the action joints' targets `q` (already clamped) and their
    /// velocities `qd` (the targets' rate of change). The kinematic arm is
    /// sent to the poses of `q` by the end of the next step; the finger
    /// motors track `q` with `qd` as velocity feed-forward, so a moving
    /// target is followed without lag.
    pub fn set_targets(&mut self, world: &mut PhysicsWorld, q: &[f32], qd: &[f32]) {
        let k = self.kinematic_q.len();
        self.kinematic_q.copy_from_slice(&q[..k]);
        self.kinematic_qd.copy_from_slice(&qd[..k]);
        let root_now = self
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
        // The mounts start the step on the hand root, moving as it will.
        if let (Some(now), Some(next)) = (root_now, poses.last().copied()) {
            let dt = world.integration_parameters.dt;
            let (axis, mut angle) = (next.rotation * now.rotation.inverse()).to_axis_angle();
            if angle > std::f32::consts::PI {
                angle -= 2.0 * std::f32::consts::PI;
            }
            let angvel = axis * (angle / dt);
            let linvel = (next.translation - now.translation) / dt;
            for (m, _) in &self.fingers {
                let Some(mb) = world.multibody_joints.get_multibody_mut(*m) else {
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
            if let Some((data, axis)) = finger_joint_data(world, j) {
                let (stiffness, damping, _, _) = motor_gains(axis);
                data.set_motor(axis, target, vel, stiffness, damping);
            }
        }
    }

    /// The robot's joint layout.
    pub fn table(&self) -> &'static RobotTable {
        self.table
    }

    /// Limits of the action joints (rad or m), in action order.
    pub fn action_limits(&self) -> Vec<[f32; 2]> {
        self.action.iter().map(|j| j.limits).collect()
    }

    /// Saturates every finger joint at its servo's rated speed
    /// ([`SERVO_SPEED_LIMIT`]; a gripper jaw at its own).
    pub fn saturate_speeds(&self, world: &mut PhysicsWorld) {
        for (m, limits) in &self.fingers {
            if let Some(mb) = world.multibody_joints.get_multibody_mut(*m) {
                for (v, l) in mb
                    .generalized_velocity_mut()
                    .iter_mut()
                    .skip(ROOT_DOF)
                    .zip(limits)
                {
                    *v = v.clamp(-l, *l);
                }
            }
        }
    }

    /// Position (rad or m) and velocity (rad/s or m/s) of one joint; a
    /// kinematic joint's are its target's.
    fn coordinate(&self, world: &PhysicsWorld, j: &SimJoint) -> (f32, f32) {
        match j.at {
            JointAt::Kinematic(i) => (self.kinematic_q[i], self.kinematic_qd[i]),
            JointAt::Finger {
                multibody,
                link,
                dof,
                axis,
            } => world
                .multibody_joints
                .get_multibody(multibody)
                .and_then(|mb| {
                    let q = mb.link(link)?.joint().coords()[coordinate_index(axis)];
                    Some((q, *mb.generalized_velocity().get(dof)?))
                })
                .unwrap_or((0.0, 0.0)),
        }
    }

    /// Positions and velocities of the action joints.
    pub fn joint_state(&self, world: &PhysicsWorld) -> (Vec<f32>, Vec<f32>) {
        self.action
            .iter()
            .map(|j| self.coordinate(world, j))
            .unzip()
    }

    /// Positions and velocities of every robot joint (for state snapshots):
    /// the kinematic arm (and wrist) joints, then each finger's joints in
    /// multibody order.
    pub fn full_state(&self, world: &PhysicsWorld) -> (Vec<f32>, Vec<f32>) {
        let mut q: Vec<f32> = self.kinematic_q.clone();
        let mut v: Vec<f32> = self.kinematic_qd.clone();
        for (m, _) in &self.fingers {
            let Some(mb) = world.multibody_joints.get_multibody(*m) else {
                continue;
            };
            let vel = mb.generalized_velocity();
            for link in mb.links().skip(1) {
                if let Some(axis) = free_axis(&link.joint().data) {
                    q.push(link.joint().coords()[coordinate_index(axis)]);
                    v.push(vel[link.assembly_id()]);
                }
            }
        }
        (q, v)
    }

    /// Number of kinematic (arm and wrist) joints.
    pub fn kinematic_dof(&self) -> usize {
        self.kinematic_q.len()
    }

    /// World pose of a frame.
    fn frame_pose(&self, world: &PhysicsWorld, f: &Frame) -> Pose {
        world
            .bodies
            .get(f.body)
            .map(|b| *b.position() * f.offset)
            .unwrap_or(Pose::IDENTITY)
    }

    /// Pose of the arm's flange (tool0, panda_link8) in the world (= base) frame.
    pub fn flange_pose(&self, world: &PhysicsWorld) -> Pose {
        self.frame_pose(world, &self.flange)
    }

    /// World position of the gripper's tool centre point (`None` for a hand).
    pub fn tcp(&self, world: &PhysicsWorld) -> Option<Vector> {
        self.tcp.map(|f| self.frame_pose(world, &f).translation)
    }

    /// World positions of the fingertips, in [`RobotTable::fingertips`]
    /// order (thumb first; none for a gripper).
    pub fn fingertips(&self, world: &PhysicsWorld) -> Vec<Vector> {
        self.tips
            .iter()
            .map(|f| self.frame_pose(world, f).translation)
            .collect()
    }
}

/// The joint data of finger joint `j` and its free axis; `None` for a kinematic joint.
fn finger_joint_data(
    world: &mut PhysicsWorld,
    j: SimJoint,
) -> Option<(&mut GenericJoint, JointAxis)> {
    let JointAt::Finger {
        multibody,
        link,
        axis,
        ..
    } = j.at
    else {
        return None;
    };
    let mb = world.multibody_joints.get_multibody_mut(multibody)?;
    Some((&mut mb.link_mut(link)?.joint.data, axis))
}
