//! `dexbridge robot`: the UR5 + Adapt Hand's kinematics at the command line.
//!
//! - `fk`: tool0 pose in base_link for six arm joint positions (URDF chain);
//! - `ik`: the arm configuration nearest a reference that reaches a tool0
//!   pose (analytic UR5 IK, damped least squares near singularities);
//! - `info`: joints, limits, couplings and masses of the model.
//!
//! Every command reads the URDF compiled into the binary unless `--urdf`
//! names another file; `--json` prints one JSON object instead of text.

use std::fmt::Write as _;
use std::io::Write as _;
use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Args, Subcommand};
use dexbridge_robot::joints::{self, ACTION_DIM, ARM_DOF, ARM_JOINTS};
use dexbridge_robot::kinematics::ur5::{self, IkSolution};
use dexbridge_robot::kinematics::{JointRole, RobotModel};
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

/// The model source shared by every subcommand.
#[derive(Debug, Args)]
pub struct ModelArgs {
    /// URDF to use instead of the built-in assets/ur5_adapt_hand.urdf.
    #[arg(long, value_name = "PATH")]
    pub urdf: Option<PathBuf>,
    /// Print one JSON object instead of text.
    #[arg(long)]
    pub json: bool,
}

/// `dexbridge robot` subcommands.
#[derive(Debug, Subcommand)]
pub enum RobotCommand {
    /// Pose of tool0 in base_link (position m, quaternion w x y z).
    Fk {
        /// The six arm joint positions, rad (shoulder pan .. wrist 3).
        #[arg(long, num_args = 6, required = true, allow_hyphen_values = true,
              value_names = ["Q1", "Q2", "Q3", "Q4", "Q5", "Q6"])]
        joints: Vec<f64>,
        #[command(flatten)]
        model: ModelArgs,
    },
    /// Arm joint positions that put tool0 at a pose in base_link.
    Ik {
        /// Target position (m) and orientation quaternion (w x y z, normalised here).
        #[arg(long, num_args = 7, required = true, allow_hyphen_values = true,
              value_names = ["X", "Y", "Z", "QW", "QX", "QY", "QZ"])]
        pose: Vec<f64>,
        /// Reference configuration, rad; the nearest solution wins
        /// [default: 0 -pi/2 pi/2 -pi/2 -pi/2 0].
        #[arg(long, num_args = 6, allow_hyphen_values = true,
              value_names = ["Q1", "Q2", "Q3", "Q4", "Q5", "Q6"])]
        near: Option<Vec<f64>>,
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
        RobotCommand::Fk { joints, model } => fk(&joints, &model),
        RobotCommand::Ik { pose, near, model } => ik(&pose, near.as_deref(), &model),
        RobotCommand::Info { model } => info(&model),
    }
}

fn load_model(args: &ModelArgs) -> anyhow::Result<RobotModel> {
    let model = match &args.urdf {
        Some(path) => RobotModel::load(path),
        None => RobotModel::embedded(),
    };
    model.context("loading the robot model")
}

/// Six finite joint values (clap already checked the count).
fn arm_joints(values: &[f64], what: &str) -> anyhow::Result<[f64; ARM_DOF]> {
    let q: [f64; ARM_DOF] = values
        .try_into()
        .with_context(|| format!("{what} needs {ARM_DOF} values, got {}", values.len()))?;
    if let Some(i) = q.iter().position(|v| !v.is_finite()) {
        bail!(
            "{what}: {} = {} is not a finite number",
            ARM_JOINTS[i],
            q[i]
        );
    }
    Ok(q)
}

fn arm_action(q: &[f64; ARM_DOF]) -> [f64; ACTION_DIM] {
    let mut a = [0.0; ACTION_DIM];
    a[..ARM_DOF].copy_from_slice(q);
    a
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
    let q = arm_joints(joints, "--joints")?;
    let model = load_model(args)?;
    let limits = model.action_limits();
    for i in 0..ARM_DOF {
        let (lo, hi) = limits[i];
        if q[i] < lo || q[i] > hi {
            tracing::warn!(
                "{} = {} is outside its limits [{lo}, {hi}]",
                ARM_JOINTS[i],
                q[i]
            );
        }
    }
    let pose = model
        .chain("tool0")
        .context("tool0")?
        .pose_action(&arm_action(&q));
    let mut out = String::new();
    if args.json {
        let mut v = pose_json(&pose);
        v["link"] = json!("tool0");
        v["frame"] = json!("base_link");
        v["joints"] = json!(q);
        writeln!(out, "{v}")?;
    } else {
        let t = pose.translation.vector;
        let r = pose.rotation;
        writeln!(out, "tool0 in base_link")?;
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
    let target = parse_pose(pose)?;
    let near = match near {
        Some(v) => arm_joints(v, "--near")?,
        None => HOME,
    };
    let model = load_model(args)?;
    let limits = model.action_limits();
    for i in 0..ARM_DOF {
        let (lo, hi) = limits[i];
        if near[i] < lo || near[i] > hi {
            bail!(
                "--near: {} = {} is outside its limits [{lo}, {hi}]",
                ARM_JOINTS[i],
                near[i]
            );
        }
    }
    let best: IkSolution = ur5::ik_nearest_weighted(&target, &near, &ur5::DEFAULT_WEIGHTS)?;
    let all = ur5::ik(&target).unwrap_or_default();

    // The solver is the DH model; check it against the URDF in use.
    let urdf_pose = model
        .chain("tool0")
        .context("tool0")?
        .pose_action(&arm_action(&best.q));
    let (dp, dr) = ur5::pose_error(&urdf_pose, &target);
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

fn info(args: &ModelArgs) -> anyhow::Result<()> {
    let model = load_model(args)?;
    let action_name = |i: usize| joints::action_joints().nth(i).unwrap_or("?");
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
            "action": ACTION_DIM,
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
        "{}: {} joints, {} movable ({ACTION_DIM} action, {n_coupled} coupled), {} links",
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
        "hand mass (below tool0): {hand_mass:.4} kg; total: {total_mass:.4} kg"
    )?;
    emit(&out)
}
