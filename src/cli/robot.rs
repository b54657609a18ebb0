//! `dexbridge robot`: the robots' kinematics at the command line.
//!
//! `--robot` picks the robot: `ur5-adapt-hand` (the default), `franka` (the
//! Panda with the Franka Hand) or `franka-adapt-hand`.
//!
//! - `fk`: the flange pose (tool0 in base_link, panda_link8 in panda_link0)
//!   for the arm joint positions (URDF chain);
//! - `ik`: arm joint positions that reach a flange pose: for the UR5 the
//!   analytic solution nearest a reference (damped least squares near
//!   singularities), for the Panda differential IK with null-space joint
//!   centring from a start;
//! - `info`: joints, limits, couplings (mimics) and masses of the model.
//!
//! Every command reads the robot's URDF compiled into the binary unless
//! `--urdf` names another file; `--json` prints one JSON object instead of text.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use dexbridge_robot::joints::{RobotTable, ARM_DOF, FRANKA, FRANKA_ADAPT_HAND, UR5_ADAPT_HAND};
use dexbridge_robot::kinematics::panda::{self, IkOptions};
use dexbridge_robot::kinematics::ur5::{self, IkSolution};
use dexbridge_robot::kinematics::{self, JointRole, RobotModel};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};
use serde_json::json;

/// Reference configuration `ik` picks the nearest solution to by default:
/// elbow up, tool pointing down.
const HOME: [f64; ARM_DOF] = [
    0.0,
    -std::f64::consts::FRAC_PI_2,
    std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    -std::f64::consts::FRAC_PI_2,
    0.0,
];

/// The robots `--robot` names.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Robot {
    /// UR5 with the Adapt Hand on tool0 (6 arm + 15 hand actions).
    Ur5AdaptHand,
    /// Franka Panda with the Franka Hand (7 arm + 1 finger actions).
    Franka,
    /// Franka Panda with the Adapt Hand on panda_link8 (7 + 15 actions).
    FrankaAdaptHand,
}

impl Robot {
    /// The robot's joint table.
    pub fn table(self) -> &'static RobotTable {
        match self {
            Robot::Ur5AdaptHand => &UR5_ADAPT_HAND,
            Robot::Franka => &FRANKA,
            Robot::FrankaAdaptHand => &FRANKA_ADAPT_HAND,
        }
    }
}

/// The model source shared by every subcommand.
#[derive(Debug, Args)]
pub struct ModelArgs {
    /// The robot.
    #[arg(long, value_enum, default_value_t = Robot::Ur5AdaptHand)]
    pub robot: Robot,
    /// URDF to use instead of the robot's built-in one (assets/<robot>.urdf).
    #[arg(long, value_name = "PATH")]
    pub urdf: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// `dexbridge robot` subcommands.
#[derive(Debug, Subcommand)]
pub enum RobotCommand {
    /// Pose of the flange (tool0 in base_link; panda_link8 in panda_link0 for
    /// the Panda): position m, quaternion w x y z.
    Fk {
        /// The arm joint positions, rad: six for the UR5 (shoulder pan ..
        /// wrist 3), seven for the Panda (panda_joint1 .. panda_joint7).
        #[arg(long, num_args = 6, required = true, allow_hyphen_values = true,
              value_names = ["Q1", "Q2", "Q3", "Q4", "Q5", "Q6"])]
        joints: Vec<f64>,
        /// The Panda's seventh joint position, after the six of --joints.
        #[arg(hide = true, allow_hyphen_values = true, value_name = "Q7")]
        joint7: Option<f64>,
        #[command(flatten)]
        model: ModelArgs,
    },
    /// Arm joint positions that put the flange at a pose (tool0 in base_link;
    /// panda_link8 in panda_link0 for the Panda).
    Ik {
        /// Target position (m) and orientation quaternion (w x y z, normalised here).
        #[arg(long, num_args = 7, required = true, allow_hyphen_values = true,
              value_names = ["X", "Y", "Z", "QW", "QX", "QY", "QZ"])]
        pose: Vec<f64>,
        /// Reference configuration, rad; for the UR5 the nearest solution wins
        /// [default: 0 -pi/2 pi/2 -pi/2 -pi/2 0]; for the Panda (seven
        /// values) the differential IK starts there [default: the ready pose
        /// 0 -pi/4 0 -3pi/4 0 pi/2 pi/4].
        #[arg(long, num_args = 6, allow_hyphen_values = true,
              value_names = ["Q1", "Q2", "Q3", "Q4", "Q5", "Q6"])]
        near: Option<Vec<f64>>,
        /// The Panda's seventh reference joint position, after the six of --near.
        #[arg(hide = true, allow_hyphen_values = true, value_name = "Q7")]
        near7: Option<f64>,
        #[command(flatten)]
        model: ModelArgs,
    },
    /// Joints (type, limits, action index or coupling) and link masses.
    Info {
        #[command(flatten)]
        model: ModelArgs,
    },
}

/// Runs a `dexbridge robot` subcommand.
pub fn run(cmd: RobotCommand) -> anyhow::Result<()> {
    match cmd {
        RobotCommand::Fk {
            mut joints,
            joint7,
            model,
        } => {
            joints.extend(joint7);
            fk(&joints, &model)
        }
        RobotCommand::Ik {
            pose,
            near,
            near7,
            model,
        } => {
            let near = match (near, near7) {
                (Some(mut v), q7) => {
                    v.extend(q7);
                    Some(v)
                }
                (None, Some(q7)) => {
                    bail!("unexpected value {q7}: give joint positions with --near")
                }
                (None, None) => None,
            };
            ik(&pose, near.as_deref(), &model)
        }
        RobotCommand::Info { model } => info(&model),
    }
}

fn load_model(args: &ModelArgs) -> anyhow::Result<RobotModel> {
    let table = args.robot.table();
    let model = match &args.urdf {
        Some(path) => RobotModel::load_robot(path, table),
        None => RobotModel::embedded_robot(table),
    };
    model.context("loading the robot model")
}

/// One finite value per arm joint of the robot.
fn arm_values(values: &[f64], what: &str, table: &RobotTable) -> anyhow::Result<Vec<f64>> {
    let n = table.arm_dof();
    if values.len() != n {
        bail!(
            "{what}: the {} needs {n} joint positions ({} .. {}), got {}",
            table.name,
            table.arm_joints[0],
            table.arm_joints[n - 1],
            values.len()
        );
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        bail!(
            "{what}: {} = {} is not a finite number",
            table.arm_joints[i],
            values[i]
        );
    }
    Ok(values.to_vec())
}

/// [`arm_values`] as the array an `N`-joint solver takes.
fn arm_joints<const N: usize>(
    values: &[f64],
    what: &str,
    table: &RobotTable,
) -> anyhow::Result<[f64; N]> {
    let q = arm_values(values, what, table)?;
    q.as_slice()
        .try_into()
        .with_context(|| format!("{what}: {} joint positions, the solver takes {N}", q.len()))
}

/// The action vector with the arm at `q` and the hand at zero.
fn arm_action(q: &[f64], table: &RobotTable) -> Vec<f64> {
    let mut a = vec![0.0; table.action_dim()];
    a[..q.len()].copy_from_slice(q);
    a
}

/// Refuses a reference configuration outside the model's joint limits.
fn check_within_limits(q: &[f64], what: &str, model: &RobotModel) -> anyhow::Result<()> {
    let limits = model.action_ranges();
    for (i, v) in q.iter().enumerate() {
        let (lo, hi) = limits[i];
        if *v < lo || *v > hi {
            bail!(
                "{what}: {} = {v} is outside its limits [{lo}, {hi}]",
                model.table().arm_joints[i]
            );
        }
    }
    Ok(())
}

fn pose_json(p: &Isometry3<f64>) -> serde_json::Value {
    let t = p.translation.vector;
    let r = p.rotation;
    json!({ "position": [t.x, t.y, t.z], "quaternion": [r.w, r.i, r.j, r.k] })
}

fn fmt_list(v: &[f64]) -> String {
    // Rounding first and `+ 0.0` avoid printing "-0.000000".
    v.iter()
        .map(|x| format!("{:.6}", (x * 1e6).round() / 1e6 + 0.0))
        .collect::<Vec<_>>()
        .join(" ")
}

/// Writes a finished report to stdout; a closed pipe (`| head`) is not an error.
fn emit(text: &str) -> anyhow::Result<()> {
    let mut stdout = std::io::stdout().lock();
    match stdout
        .write_all(text.as_bytes())
        .and_then(|()| stdout.flush())
    {
        Err(e) if e.kind() != std::io::ErrorKind::BrokenPipe => Err(e).context("writing to stdout"),
        _ => Ok(()),
    }
}

fn fk(joints: &[f64], args: &ModelArgs) -> anyhow::Result<()> {
    let table = args.robot.table();
    let q = arm_values(joints, "--joints", table)?;
    let model = load_model(args)?;
    let limits = model.action_ranges();
    for (i, v) in q.iter().enumerate() {
        let (lo, hi) = limits[i];
        if *v < lo || *v > hi {
            tracing::warn!(
                "{} = {v} is outside its limits [{lo}, {hi}]",
                table.arm_joints[i]
            );
        }
    }
    let pose = model
        .chain(table.flange)
        .context(table.flange)?
        .pose_actions(&arm_action(&q, table))?;
    let mut out = String::new();
    if args.json {
        let mut v = pose_json(&pose);
        v["link"] = json!(table.flange);
        v["frame"] = json!(table.base_link);
        v["joints"] = json!(q);
        writeln!(out, "{v}")?;
    } else {
        let t = pose.translation.vector;
        let r = pose.rotation;
        writeln!(out, "{} in {}", table.flange, table.base_link)?;
        writeln!(out, "position (m):         {}", fmt_list(&[t.x, t.y, t.z]))?;
        writeln!(
            out,
            "quaternion (w x y z): {}",
            fmt_list(&[r.w, r.i, r.j, r.k])
        )?;
    }
    emit(&out)
}

/// Parses `x y z qw qx qy qz` into a pose, normalising the quaternion.
fn parse_pose(v: &[f64]) -> anyhow::Result<Isometry3<f64>> {
    let [x, y, z, w, i, j, k]: [f64; 7] = v
        .try_into()
        .with_context(|| format!("--pose needs 7 values (x y z qw qx qy qz), got {}", v.len()))?;
    if ![x, y, z].iter().all(|c| c.is_finite()) {
        bail!("--pose: the position ({x}, {y}, {z}) must be finite");
    }
    let q = Quaternion::new(w, i, j, k);
    let n = q.norm();
    if !n.is_finite() || n < 1e-9 {
        bail!("--pose: the quaternion ({w}, {i}, {j}, {k}) must be finite and non-zero (norm {n})");
    }
    Ok(Isometry3::from_parts(
        Translation3::new(x, y, z),
        UnitQuaternion::from_quaternion(q),
    ))
}

fn ik(pose: &[f64], near: Option<&[f64]>, args: &ModelArgs) -> anyhow::Result<()> {
    if args.robot != Robot::Ur5AdaptHand {
        return ik_panda(pose, near, args);
    }
    let table = args.robot.table();
    let target = parse_pose(pose)?;
    let near = match near {
        Some(v) => arm_joints::<ARM_DOF>(v, "--near", table)?,
        None => HOME,
    };
    let model = load_model(args)?;
    check_within_limits(&near, "--near", &model)?;
    let best: IkSolution = ur5::ik_nearest_weighted(&target, &near, &ur5::DEFAULT_WEIGHTS)?;
    let all = ur5::ik(&target).unwrap_or_default();

    // The solver is the DH model; check it against the URDF in use.
    let urdf_pose = model
        .chain(table.flange)
        .context(table.flange)?
        .pose_actions(&arm_action(&best.q, table))?;
    let (dp, dr) = kinematics::pose_error(&urdf_pose, &target);
    if dp > ur5::POSITION_TOLERANCE || dr > ur5::ROTATION_TOLERANCE {
        bail!(
            "the URDF's arm does not match the UR5 DH model: its tool0 misses the target by {dp:.3e} m, {dr:.3e} rad"
        );
    }

    let mut out = String::new();
    if args.json {
        let v = json!({
            "joints": best.q,
            "method": best.method.as_str(),
            "position_error": best.position_error,
            "rotation_error": best.rotation_error,
            "near": near,
            "target": pose_json(&target),
            "solutions": all,
        });
        writeln!(out, "{v}")?;
    } else {
        writeln!(out, "joints (rad):   {}", fmt_list(&best.q))?;
        writeln!(
            out,
            "method:         {} (residual {:.1e} m, {:.1e} rad; {} analytic solutions)",
            best.method.as_str(),
            best.position_error,
            best.rotation_error,
            all.len()
        )?;
    }
    emit(&out)
}

/// `ik` for the Panda: differential IK with null-space centring from `near`.
fn ik_panda(pose: &[f64], near: Option<&[f64]>, args: &ModelArgs) -> anyhow::Result<()> {
    let table = args.robot.table();
    let target = parse_pose(pose)?;
    let start = match near {
        Some(v) => arm_joints::<{ panda::DOF }>(v, "--near", table)?,
        None => panda::READY,
    };
    let model = load_model(args)?;
    check_within_limits(&start, "--near", &model)?;
    let best = panda::ik(&target, &start, &IkOptions::default())?;

    // The solver is the DH model; check it against the URDF in use.
    let urdf_pose = model
        .chain(table.flange)
        .context(table.flange)?
        .pose_actions(&arm_action(&best.q, table))?;
    let (dp, dr) = kinematics::pose_error(&urdf_pose, &target);
    let opts = IkOptions::default();
    if dp > opts.position_tolerance || dr > opts.rotation_tolerance {
        bail!(
            "the URDF's arm does not match the Panda DH model: its {} misses the target by {dp:.3e} m, {dr:.3e} rad",
            table.flange
        );
    }

    let mut out = String::new();
    if args.json {
        let v = json!({
            "joints": best.q,
            "method": "differential",
            "position_error": best.position_error,
            "rotation_error": best.rotation_error,
            "near": start,
            "target": pose_json(&target),
            "iterations": best.iterations,
            "starts": best.starts,
        });
        writeln!(out, "{v}")?;
    } else {
        writeln!(out, "joints (rad):   {}", fmt_list(&best.q))?;
        writeln!(
            out,
            "method:         differential, null-space centring (residual {:.1e} m, {:.1e} rad; {} iterations from {} start{})",
            best.position_error,
            best.rotation_error,
            best.iterations,
            best.starts,
            if best.starts == 1 { "" } else { "s" }
        )?;
    }
    emit(&out)
}

fn info(args: &ModelArgs) -> anyhow::Result<()> {
    let model = load_model(args)?;
    let table = model.table();
    let action_dim = model.action_dim();
    let action_name = |i: usize| table.action_joints().nth(i).unwrap_or("?");
    let hand_mass = model.hand_mass();
    let total_mass: f64 = model.links().iter().map(|l| l.mass).sum();
    let n_coupled = model
        .movable_joints()
        .filter(|j| matches!(j.role, JointRole::Coupled { .. }))
        .count();
    let mut out = String::new();

    if args.json {
        let joints: Vec<_> = model
            .joints()
            .iter()
            .map(|j| {
                let (action_index, coupled) = match j.role {
                    JointRole::Action(i) => (json!(i), json!(null)),
                    JointRole::Coupled { leader, ratio } => (
                        json!(null),
                        json!({ "leader": action_name(leader), "ratio": ratio }),
                    ),
                    JointRole::Fixed => (json!(null), json!(null)),
                };
                json!({
                    "name": j.name,
                    "type": j.kind.as_str(),
                    "parent": j.parent,
                    "child": j.child,
                    "lower": j.limits.map(|l| l.0),
                    "upper": j.limits.map(|l| l.1),
                    "velocity": j.velocity_limit,
                    "effort": j.effort_limit,
                    "action_index": action_index,
                    "coupled": coupled,
                })
            })
            .collect();
        let links: Vec<_> = model
            .links()
            .iter()
            .map(|l| json!({ "name": l.name, "mass": l.mass }))
            .collect();
        let v = json!({
            "name": model.name(),
            "movable": model.num_movable(),
            "action": action_dim,
            "coupled": n_coupled,
            "joints": joints,
            "links": links,
            "hand_mass": hand_mass,
            "total_mass": total_mass,
        });
        writeln!(out, "{v}")?;
        return emit(&out);
    }

    writeln!(
        out,
        "{}: {} joints, {} movable ({action_dim} action, {n_coupled} coupled), {} links",
        model.name(),
        model.joints().len(),
        model.num_movable(),
        model.links().len()
    )?;
    writeln!(
        out,
        "{:<34} {:<10} {:>9} {:>9}  role",
        "joint", "type", "lower", "upper"
    )?;
    for j in model.joints() {
        let (lo, hi) = match j.limits {
            Some((lo, hi)) => (format!("{lo:.4}"), format!("{hi:.4}")),
            None => ("-".to_string(), "-".to_string()),
        };
        let role = match j.role {
            JointRole::Action(i) => format!("action {i}"),
            JointRole::Coupled { leader, ratio } => format!("= {ratio} x {}", action_name(leader)),
            JointRole::Fixed => "fixed".to_string(),
        };
        writeln!(
            out,
            "{:<34} {:<10} {lo:>9} {hi:>9}  {role}",
            j.name,
            j.kind.as_str()
        )?;
    }
    writeln!(out, "{:<34} {:>9}", "link", "mass (kg)")?;
    for l in model.links() {
        writeln!(out, "{:<34} {:>9.4}", l.name, l.mass)?;
    }
    writeln!(
        out,
        "hand mass (below {}): {hand_mass:.4} kg; total: {total_mass:.4} kg",
        table.flange
    )?;
    emit(&out)
}
