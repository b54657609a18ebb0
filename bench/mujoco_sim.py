#!/usr/bin/env python3
"""MuJoCo peer of `dexbridge bench sim`.

Loads our URDF with MuJoCo's URDF importer, adds the task's support boxes,
floor and free cube, puts position actuators on the 21 action joints (the
importer already turns the 7 URDF `mimic` tags into joint equality
constraints), and replays the joint targets one rapier episode applied,
timing each control step (set `ctrl`, one `mj_step` of 10 ms).

The Rust command writes the episode file and calls this script; run by hand:

    python bench/mujoco_sim.py --urdf assets/ur5_adapt_hand.urdf \
        --episode episode.json [--repeats 5]

It prints one JSON object on stdout. The episode file holds the scene
(boxes, cube start, sizes, friction), the action joint names, the
couplings, the home configuration and the per-step targets.

The controller mirrors src/sim/robot.rs: the arm's acceleration-based
servos (stiffness 3600, damping 120 per unit inertia) become force servos
scaled by the arm's joint-space inertia at home; the hand's force servos
keep their gains and force limits; robot links are gravity-compensated,
hand joints carry 2e-4 kg m^2 of armature, and the robot does not collide
with itself.
"""

import argparse
import json
import os
import re
import sys
import tempfile
import time

try:
    import mujoco
    import numpy as np
except ImportError as e:  # one clear line for the Rust side to show
    print(
        f"cannot import {e.name}: install it with "
        "`python3 -m venv build/venv-bench && build/venv-bench/bin/pip install -r bench/requirements-bench.txt`",
        file=sys.stderr,
    )
    sys.exit(2)

ARM_DOF = 6
# src/sim/robot.rs gains: (stiffness, damping, max force); the arm's are per unit inertia.
ARM_GAINS = (3600.0, 120.0, None)
WRIST_GAINS = (60.0, 1.5, 20.0)
HAND_GAINS = (4.0, 0.08, 3.0)
HAND_ARMATURE = 2e-4

# Contact filtering: the robot touches the scene but not itself.
ROBOT_CONTYPE, ROBOT_CONAFFINITY = 1, 0
SCENE_CONTYPE, SCENE_CONAFFINITY = 1, 1

# The solver settings of the headline figure, then the variants timed for context.
HEADLINE = {"name": "newton-default", "solver": "newton", "iterations": 100, "ls_iterations": 50}
VARIANTS = [
    {"name": "newton-4-iterations", "solver": "newton", "iterations": 4, "ls_iterations": 8},
    {"name": "pgs-4-iterations", "solver": "pgs", "iterations": 4, "ls_iterations": 8},
]


def urdf_with_compiler(urdf_path: str) -> str:
    """A copy of the URDF with MuJoCo compiler settings, in a temp dir."""
    with open(urdf_path, encoding="utf-8") as f:
        text = f.read()
    extra = (
        '<mujoco><compiler discardvisual="true" fusestatic="false" '
        'balanceinertia="true" angle="radian"/></mujoco>'
    )
    text, n = re.subn(r"(<robot\b[^>]*>)", r"\1" + extra, text, count=1)
    if n != 1:
        raise SystemExit(f"{urdf_path}: no <robot> element")
    out = os.path.join(tempfile.mkdtemp(prefix="dexbridge-mj-"), "robot.urdf")
    with open(out, "w", encoding="utf-8") as f:
        f.write(text)
    return out


def build(urdf_path: str, ep: dict, solver: dict):
    """Compiles the scene; returns (model, action joint qpos/dof addresses, cube joint qpos address)."""
    spec = mujoco.MjSpec.from_file(urdf_with_compiler(urdf_path))
    opt = spec.option
    opt.timestep = ep["dt"]
    opt.gravity = [0.0, 0.0, -9.81]
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    opt.solver = {
        "newton": mujoco.mjtSolver.mjSOL_NEWTON,
        "pgs": mujoco.mjtSolver.mjSOL_PGS,
        "cg": mujoco.mjtSolver.mjSOL_CG,
    }[solver["solver"]]
    opt.iterations = solver["iterations"]
    opt.ls_iterations = solver["ls_iterations"]

    for body in spec.bodies:
        if body.name != "world":
            body.gravcomp = 1.0
    friction = ep["friction"]
    for geom in spec.geoms:
        geom.contype, geom.conaffinity = ROBOT_CONTYPE, ROBOT_CONAFFINITY
        geom.friction = [friction, 0.005, 0.0001]

    world = spec.worldbody
    half = ep["box_side"] / 2.0
    for i, c in enumerate(ep["boxes"]):
        world.add_geom(
            name=f"box{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[half, half, half],
            pos=c,
            friction=[friction, 0.005, 0.0001],
            contype=SCENE_CONTYPE,
            conaffinity=SCENE_CONAFFINITY,
        )
    world.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[2.0, 2.0, 0.1],
        friction=[friction, 0.005, 0.0001],
        contype=SCENE_CONTYPE,
        conaffinity=SCENE_CONAFFINITY,
    )
    cube = world.add_body(name="cube", pos=ep["cube_start"])
    cube.add_freejoint(name="cube_free")
    c = ep["cube_side"] / 2.0
    cube.add_geom(
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[c, c, c],
        mass=ep["cube_mass"],
        friction=[friction, 0.005, 0.0001],
        contype=SCENE_CONTYPE,
        conaffinity=SCENE_CONAFFINITY,
    )

    hand_joints = set(ep["action_joints"][ARM_DOF:]) | {f for f, _, _ in ep["couplings"]}
    for j in spec.joints:
        if j.name in hand_joints:
            j.armature = HAND_ARMATURE
    for i, name in enumerate(ep["action_joints"]):
        kp, kv, fmax = ARM_GAINS if i < ARM_DOF else WRIST_GAINS if i < ARM_DOF + 2 else HAND_GAINS
        act = spec.add_actuator(name=f"{name}_servo", target=name)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=kp, kv=kv)
        if fmax is not None:
            act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
            act.forcerange = [-fmax, fmax]
    model = spec.compile()

    qadr = [model.jnt_qposadr[model.joint(n).id] for n in ep["action_joints"]]
    dadr = [model.jnt_dofadr[model.joint(n).id] for n in ep["action_joints"]]
    follow = [
        (model.jnt_qposadr[model.joint(f).id], ep["action_joints"].index(l), r)
        for f, l, r in ep["couplings"]
    ]
    cube_q = model.jnt_qposadr[model.joint("cube_free").id]

    # Acceleration-based arm servos: scale the gains by the joint-space inertia at home.
    data = mujoco.MjData(model)
    set_home(model, data, ep, qadr, follow, cube_q)
    mass = np.zeros((model.nv, model.nv))
    try:
        mujoco.mj_fullM(model, data, mass)  # MuJoCo 4
    except TypeError:
        mujoco.mj_fullM(model, mass, data.qM)  # MuJoCo 3
    for i in range(ARM_DOF):
        m = mass[dadr[i], dadr[i]]
        kp, kv = ARM_GAINS[0] * m, ARM_GAINS[1] * m
        model.actuator_gainprm[i, 0] = kp
        model.actuator_biasprm[i, 1] = -kp
        model.actuator_biasprm[i, 2] = -kv
    return model, qadr, follow, cube_q


def set_home(model, data, ep, qadr, follow, cube_q):
    """Robot at the home configuration, cube at its start, at rest."""
    mujoco.mj_resetData(model, data)
    home = ep["home"]
    for a, q in zip(qadr, home):
        data.qpos[a] = q
    for a, leader, ratio in follow:
        data.qpos[a] = ratio * home[leader]
    data.qpos[cube_q : cube_q + 3] = ep["cube_start"]
    data.qpos[cube_q + 3 : cube_q + 7] = [1.0, 0.0, 0.0, 0.0]
    data.ctrl[:] = home
    mujoco.mj_forward(model, data)


def replay(urdf: str, ep: dict, solver: dict, repeats: int) -> dict:
    t_build = time.perf_counter()
    model, qadr, follow, cube_q = build(urdf, ep, solver)
    build_s = time.perf_counter() - t_build
    data = mujoco.MjData(model)
    targets = np.asarray(ep["targets"], dtype=np.float64)
    rest = ep["rest_height"]
    step_ns = []
    ncon = niter = 0
    max_h = -1e9
    final = None
    cpu_ns = 0
    for r in range(repeats):
        set_home(model, data, ep, qadr, follow, cube_q)
        c0 = time.thread_time_ns()
        for t in targets:
            t0 = time.perf_counter_ns()
            data.ctrl[:] = t
            mujoco.mj_step(model, data)
            step_ns.append(time.perf_counter_ns() - t0)
            if r == 0:
                ncon += data.ncon
                niter += int(data.solver_niter[0])
                max_h = max(max_h, float(data.qpos[cube_q + 2]) - rest)
        cpu_ns += time.thread_time_ns() - c0
        if r == 0:
            final = [float(v) for v in data.qpos[cube_q : cube_q + 3]]
            final_speed = float(np.linalg.norm(data.qvel[model.jnt_dofadr[model.joint("cube_free").id] :][:3]))
    ns = np.sort(np.asarray(step_ns, dtype=np.float64))
    q = lambda p: float(ns[int(round((len(ns) - 1) * p))] / 1e3)
    mean_us = float(ns.mean() / 1e3)
    in_target = None
    if ep.get("target_xy"):
        (x0, x1), (y0, y1) = ep["target_xy"]
        in_target = bool(
            x0 <= final[0] <= x1 and y0 <= final[1] <= y1 and abs(final[2] - rest) < 0.01 and final_speed < 0.05
        )
    n = max(len(targets), 1)
    return {
        "mujoco_version": mujoco.__version__,
        "steps": len(targets),
        "repeats": repeats,
        "step_us": {"mean": mean_us, "p50": q(0.5), "p99": q(0.99), "max": q(1.0)},
        "steps_per_s": 1e6 / mean_us if mean_us > 0 else 0.0,
        # Per CPU-second of this thread over the replay loops (Python loop included):
        # time other processes took from the core is left out.
        "steps_per_cpu_s": len(step_ns) / (cpu_ns / 1e9) if cpu_ns > 0 else None,
        "build_s": build_s,
        "max_cube_height": max_h,
        "lifted": bool(max_h > ep["lift_height"]),
        "in_target": in_target,
        "final_cube": final,
        "solver": {
            **solver,
            "integrator": "implicitfast",
            "cone": "pyramidal",
            "timestep": ep["dt"],
            "mean_contacts": ncon / n,
            "mean_solver_iterations": niter / n,
            "nbody": int(model.nbody),
            "nv": int(model.nv),
            "neq": int(model.neq),
            "nu": int(model.nu),
        },
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--urdf", required=True, help="the robot URDF")
    p.add_argument("--episode", required=True, help="episode JSON written by dexbridge bench sim")
    p.add_argument("--repeats", type=int, default=5, help="replays of the episode to time")
    p.add_argument("--no-variants", action="store_true", help="time the headline solver settings only")
    a = p.parse_args()
    if a.repeats < 1:
        raise SystemExit("--repeats must be at least 1")
    try:
        with open(a.episode, encoding="utf-8") as f:
            ep = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise SystemExit(f"reading {a.episode}: {e}")
    out = replay(a.urdf, ep, HEADLINE, a.repeats)
    out["variants"] = []
    if not a.no_variants:
        for v in VARIANTS:
            r = replay(a.urdf, ep, v, a.repeats)
            out["variants"].append(
                {
                    "name": v["name"],
                    "steps_per_s": r["steps_per_s"],
                    "steps_per_cpu_s": r["steps_per_cpu_s"],
                    "step_us": r["step_us"],
                    "lifted": r["lifted"],
                    "max_cube_height": r["max_cube_height"],
                    "in_target": r["in_target"],
                    "mean_solver_iterations": r["solver"]["mean_solver_iterations"],
                }
            )
    json.dump(out, sys.stdout)
    print()


if __name__ == "__main__":
    main()
