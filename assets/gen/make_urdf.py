#!/usr/bin/env python3
"""Generates the robot URDFs in assets/ (edit this script, not the files):

- ur5_adapt_hand.urdf: a UR5 (CB series) from its DH parameters, carrying a
  22-joint Adapt Hand on tool0;
- franka.urdf: a Franka Panda from Franka's modified DH parameters with the
  Franka Hand (two prismatic fingers, the second mimicking the first) and its
  TCP frame;
- franka_adapt_hand.urdf: the same Panda carrying the Adapt Hand on
  panda_link8.

UR5 frames: base_link is DH frame 0 turned 180 degrees about z (the usual UR
base_link convention) and tool0 is DH frame 6, so FK(base_link -> tool0) =
Rz(pi) * prod_i [Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)].  Link i's frame is DH
frame i-1 turned by q_i; the fixed part of each DH factor is the origin of the
next joint.

Panda frames (Craig's modified DH, as Franka publishes them): panda_link<i> is
DH frame i, so FK(panda_link0 -> panda_link8) =
prod_i [Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(q_i) Tz(d_i)] * Tz(0.107); joint i's
origin is the fixed part Rx(alpha_{i-1}) Tx(a_{i-1}) Tz(d_i).  The Franka Hand
sits on the flange turned -pi/4 about z; its TCP is 0.1034 m beyond the flange.

Hand frame (palm link, origin at the wrist joints): z along the fingers, -y is
the palm side (fingers flex towards -y), index finger at -x.  The thumb sits on
a thenar bracket 10.5 cm in front of the palm and flexes back towards +y, so
thumb and finger pads close on an object between them (a 6 cm cube).

Run from the repository root: python3 assets/gen/make_urdf.py
"""
import math

PI = math.pi
D = [0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823]
A = [0.0, -0.425, -0.39225, 0.0, 0.0, 0.0]
ALPHA = [PI / 2, 0.0, 0.0, PI / 2, -PI / 2, 0.0]
ARM_MASS = [3.7, 8.393, 2.33, 1.219, 1.219, 0.1879]
ARM_JOINTS = ["shoulder_pan_joint", "shoulder_lift_joint", "elbow_joint",
              "wrist_1_joint", "wrist_2_joint", "wrist_3_joint"]
ARM_LINKS = ["shoulder_link", "upper_arm_link", "forearm_link",
             "wrist_1_link", "wrist_2_link", "wrist_3_link"]
ARM_RADIUS = [0.06, 0.054, 0.04, 0.035, 0.035, 0.032]
ARM_LIMIT = [2 * PI, 2 * PI, PI, 2 * PI, 2 * PI, 2 * PI]

FINGER_RADIUS = 0.0085
THUMB_RADIUS = 0.009
# name, x of the MCP on the palm, segment lengths MCP->PIP, PIP->DIP, DIP->tip
FINGERS = [("index", -0.024, (0.040, 0.030, 0.0175)),
           ("middle", -0.008, (0.045, 0.030, 0.0175)),
           ("ring", 0.008, (0.040, 0.030, 0.0175)),
           ("little", 0.024, (0.032, 0.020, 0.0175))]
# spread limits per finger (index leads; the others follow with ratio 0, -1, -1.5)
SPREAD = {"index": (-0.3, 0.0, None), "middle": (0.0, 0.0, 0.0),
          "ring": (0.0, 0.3, -1.0), "little": (0.0, 0.45, -1.5)}
THUMB = (0.045, 0.032, 0.0175)  # CMC2->MCP, MCP->IP, IP->tip
MOUNT_LEN = 0.05   # tool0 -> wrist joints
PALM_TOP = 0.09    # z of the finger MCP joints on the palm
THUMB_BASE = (0.0, -0.105, 0.075)

# Franka Panda, modified DH per joint i: a_{i-1}, d_i, alpha_{i-1} (DESIGN.md)
PANDA_A = [0.0, 0.0, 0.0, 0.0825, -0.0825, 0.0, 0.088]
PANDA_D = [0.333, 0.0, 0.316, 0.0, 0.384, 0.0, 0.0]
PANDA_ALPHA = [0.0, -PI / 2, PI / 2, PI / 2, -PI / 2, PI / 2, PI / 2]
PANDA_FLANGE = 0.107
PANDA_LIMIT = [(-2.8973, 2.8973), (-1.7628, 1.7628), (-2.8973, 2.8973), (-3.0718, -0.0698),
               (-2.8973, 2.8973), (-0.0175, 3.7525), (-2.8973, 2.8973)]
PANDA_VELOCITY = [2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61]
PANDA_EFFORT = [87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0]
PANDA_BASE_MASS = 2.92
PANDA_MASS = [4.971, 0.647, 3.229, 3.588, 1.226, 1.667, 0.735]
# Centre of mass of each link in its frame (the common identified models).
PANDA_COM = [(0.003875, 0.002081, -0.04762), (-0.003141, -0.02872, 0.003495),
             (0.027518, 0.039252, -0.066502), (-0.05317, 0.104419, 0.027454),
             (-0.011953, 0.041065, -0.038437), (0.060149, -0.014117, -0.010517),
             (0.010517, -0.004252, 0.061597)]
# Colliders per link in its frame: capsules ("c", radius, from, to) between two
# points and cylinders ("z", radius, length, centre) along z (joint housings).
PANDA_SHAPES = [
    [("z", 0.075, 0.14, (0, 0, 0.07))],
    [("c", 0.06, (0, 0, -0.2), (0, 0, -0.06))],
    [("z", 0.06, 0.12, (0, 0, 0)), ("c", 0.06, (0, 0, 0), (0, -0.24, 0))],
    [("c", 0.06, (0, 0, -0.1), (0, 0, -0.02)), ("c", 0.055, (0, 0, 0), (0.0825, 0, 0))],
    [("z", 0.055, 0.12, (0, 0, 0)), ("c", 0.055, (0, 0, 0), (-0.0825, 0.1, 0)),
     ("c", 0.05, (-0.0825, 0.1, 0), (-0.0825, 0.2, 0))],
    [("c", 0.05, (0, 0, -0.16), (0, 0, -0.02))],
    [("z", 0.055, 0.1, (0, 0, 0)), ("c", 0.045, (0, 0, 0), (0.088, 0, 0))],
    [("z", 0.045, 0.1, (0, 0, 0.05))],
]
HAND_TURN = -PI / 4            # Franka Hand (and its TCP) about the flange z
FINGER_BASE = 0.0584           # flange -> finger joints, m
FINGER_TRAVEL = 0.04           # each finger, m
TCP = 0.1034                   # flange -> TCP, m
HAND_BOX = (0.06, 0.2, 0.06)   # Franka Hand body (fingers slide along y)
FINGER_BOX = (0.02, 0.018, 0.054)

out = []


def w(line):
    out.append(line)


def begin(name):
    out.clear()
    w('<?xml version="1.0"?>')
    w('<!-- Generated by assets/gen/make_urdf.py: edit that script, not this file. -->')
    w(f'<robot name="{name}">')


def finish(path):
    w('</robot>')
    with open(path, "w") as fh:
        fh.write("\n".join(out) + "\n")


def f(x):
    s = f"{x:.12g}"
    return "0" if s == "-0" else s


def vec(v):
    return " ".join(f(x) for x in v)


def inertial(mass, com, ixx, iyy, izz):
    w(f'    <inertial><origin xyz="{vec(com)}" rpy="0 0 0"/><mass value="{f(mass)}"/>'
      f'<inertia ixx="{f(ixx)}" ixy="0" ixz="0" iyy="{f(iyy)}" iyz="0" izz="{f(izz)}"/></inertial>')


def cyl_inertia(m, r, length):
    """Solid cylinder along z: (ixx, iyy, izz)."""
    t = m * (3 * r * r + length * length) / 12
    return t, t, m * r * r / 2


def box_inertia(m, sx, sy, sz):
    return m * (sy * sy + sz * sz) / 12, m * (sx * sx + sz * sz) / 12, m * (sx * sx + sy * sy) / 12


def collision(geom, xyz, rpy=(0, 0, 0)):
    w(f'    <collision><origin xyz="{vec(xyz)}" rpy="{vec(rpy)}"/><geometry>{geom}</geometry></collision>')
    w(f'    <visual><origin xyz="{vec(xyz)}" rpy="{vec(rpy)}"/><geometry>{geom}</geometry></visual>')


def link_open(name):
    w(f'  <link name="{name}">')


def link_close():
    w('  </link>')


def joint(name, kind, parent, child, xyz, rpy=(0, 0, 0), axis=None, lim=None, mimic=None):
    w(f'  <joint name="{name}" type="{kind}">')
    w(f'    <parent link="{parent}"/><child link="{child}"/>')
    w(f'    <origin xyz="{vec(xyz)}" rpy="{vec(rpy)}"/>')
    if axis is not None:
        w(f'    <axis xyz="{vec(axis)}"/>')
    if lim is not None:
        lo, hi, effort, vel = lim
        w(f'    <limit lower="{f(lo)}" upper="{f(hi)}" effort="{f(effort)}" velocity="{f(vel)}"/>')
        w('    <dynamics damping="0.0" friction="0.0"/>')
    if mimic is not None:
        w(f'    <mimic joint="{mimic[0]}" multiplier="{f(mimic[1])}" offset="0"/>')
    w('  </joint>')


def capsule_link(name, mass, length, radius, tip=False):
    """A finger segment along +z from its joint; a tip segment ends its round cap at `length`."""
    link_open(name)
    cyl = length - radius if tip else length
    centre = (length - radius) / 2 if tip else length / 2
    ixx, iyy, izz = cyl_inertia(mass, radius, length)
    inertial(mass, (0, 0, length / 2), ixx, iyy, izz)
    collision(f'<capsule radius="{f(radius)}" length="{f(cyl)}"/>', (0, 0, centre))
    link_close()


def point_link(name, mass=None):
    link_open(name)
    if mass is not None:
        i = 2 * mass * 0.005 ** 2 / 5
        inertial(mass, (0, 0, 0), i, i, i)
    link_close()


def ur5_arm():
    """The UR5 from base_link to tool0."""
    link_open("base_link")
    ixx, iyy, izz = cyl_inertia(4.0, 0.075, 0.08)
    inertial(4.0, (0, 0, 0.04), ixx, iyy, izz)
    collision('<cylinder radius="0.075" length="0.08"/>', (0, 0, 0.04))
    link_close()
    parent = "base_link"
    origin = ((0, 0, 0), (0, 0, PI))
    for i in range(6):
        name, lname = ARM_JOINTS[i], ARM_LINKS[i]
        lim = ARM_LIMIT[i]
        joint(name, "revolute", parent, lname, origin[0], origin[1], axis=(0, 0, 1),
              lim=(-lim, lim, 150.0 if i < 3 else 28.0, PI))
        # The link spans the fixed part of its DH factor: Tz(d) then Tx(a).
        link_open(lname)
        r, m, d, a = ARM_RADIUS[i], ARM_MASS[i], D[i], A[i]
        com = (a / 2, 0, d / 2)
        length = max(abs(a), abs(d), 0.05)
        ixx, iyy, izz = cyl_inertia(m, r, length)
        inertial(m, com, ixx, iyy, izz)
        if abs(d) > 1e-9 and i != 5:
            # column along z from the joint to the next joint's height
            collision(f'<capsule radius="{f(r)}" length="{f(abs(d))}"/>', (0, 0, d / 2))
        if abs(a) > 1e-9:
            collision(f'<capsule radius="{f(r)}" length="{f(abs(a))}"/>', (a / 2, 0, d), (0, PI / 2, 0))
        if i == 5:
            collision(f'<cylinder radius="{f(r)}" length="{f(d)}"/>', (0, 0, d / 2))
        link_close()
        parent = lname
        origin = ((a, 0, d), (ALPHA[i], 0, 0))
    # tool0 = DH frame 6
    joint("wrist_3_link-tool0_fixed_joint", "fixed", "wrist_3_link", "tool0", origin[0], origin[1])
    point_link("tool0")


def adapt_hand(parent):
    """The Adapt Hand (mount, 2 wrist joints, 5 fingers) on the link `parent`."""
    joint(f"{parent}-hand_mount_fixed_joint", "fixed", parent, "hand_mount", (0, 0, 0))
    link_open("hand_mount")
    m = 1.03
    ixx, iyy, izz = cyl_inertia(m, 0.035, MOUNT_LEN)
    inertial(m, (0, 0, MOUNT_LEN / 2), ixx, iyy, izz)
    collision(f'<cylinder radius="0.035" length="{f(MOUNT_LEN - 0.01)}"/>', (0, 0, (MOUNT_LEN - 0.01) / 2))
    link_close()
    joint("wrist_pitch_joint", "revolute", "hand_mount", "wrist_pitch_link", (0, 0, MOUNT_LEN),
          axis=(1, 0, 0), lim=(-0.5, 0.5, 10.0, PI))
    point_link("wrist_pitch_link", 0.25)
    joint("wrist_yaw_joint", "revolute", "wrist_pitch_link", "palm", (0, 0, 0),
          axis=(0, 1, 0), lim=(-0.5, 0.5, 10.0, PI))
    link_open("palm")
    palm_size = (0.066, 0.03, PALM_TOP - 0.01)
    ixx, iyy, izz = box_inertia(0.081, *palm_size)
    inertial(0.081, (0, 0, 0.01 + palm_size[2] / 2), ixx, iyy, izz)
    collision(f'<box size="{vec(palm_size)}"/>', (0, 0, 0.01 + palm_size[2] / 2))
    # thenar bracket carrying the thumb, from the palm face out to the thumb base
    br_len = -THUMB_BASE[1] - 0.015
    collision(f'<box size="{vec((0.024, br_len, 0.025))}"/>',
              (THUMB_BASE[0], -0.015 - br_len / 2, THUMB_BASE[2] - 0.0125))
    link_close()

    for name, x, (l1, l2, l3) in FINGERS:
        lo, hi, ratio = SPREAD[name]
        mimic = None if ratio is None else ("index_spread_joint", ratio)
        joint(f"{name}_spread_joint", "revolute", "palm", f"{name}_spread_link", (x, 0, PALM_TOP),
              axis=(0, 1, 0), lim=(lo, hi, 2.0, PI), mimic=mimic)
        point_link(f"{name}_spread_link", 0.005)
        joint(f"{name}_mcp_joint", "revolute", f"{name}_spread_link", f"{name}_proximal", (0, 0, 0),
              axis=(1, 0, 0), lim=(0.0, 1.5, 2.0, PI))
        capsule_link(f"{name}_proximal", 0.02, l1, FINGER_RADIUS)
        joint(f"{name}_pip_joint", "revolute", f"{name}_proximal", f"{name}_middle", (0, 0, l1),
              axis=(1, 0, 0), lim=(0.0, 1.2, 1.0, PI))
        capsule_link(f"{name}_middle", 0.012, l2, FINGER_RADIUS)
        joint(f"{name}_dip_joint", "revolute", f"{name}_middle", f"{name}_distal", (0, 0, l2),
              axis=(1, 0, 0), lim=(0.0, 1.2, 1.0, PI), mimic=(f"{name}_pip_joint", 1.0))
        capsule_link(f"{name}_distal", 0.008, l3, FINGER_RADIUS, tip=True)
        joint(f"{name}_tip_fixed_joint", "fixed", f"{name}_distal", f"{name}_tip", (0, 0, l3))
        point_link(f"{name}_tip")

    # thumb: CMC1 flexes the thumb towards the fingers (+y), CMC2 swings it sideways
    l1, l2, l3 = THUMB
    joint("thumb_cmc1_joint", "revolute", "palm", "thumb_cmc_link", THUMB_BASE,
          axis=(-1, 0, 0), lim=(0.0, 1.5, 3.0, PI))
    point_link("thumb_cmc_link", 0.005)
    joint("thumb_cmc2_joint", "revolute", "thumb_cmc_link", "thumb_metacarpal", (0, 0, 0),
          axis=(0, 1, 0), lim=(-0.5, 0.5, 3.0, PI))
    capsule_link("thumb_metacarpal", 0.03, l1, THUMB_RADIUS)
    joint("thumb_mcp_joint", "revolute", "thumb_metacarpal", "thumb_proximal", (0, 0, l1),
          axis=(-1, 0, 0), lim=(0.0, 1.5, 2.0, PI))
    capsule_link("thumb_proximal", 0.015, l2, THUMB_RADIUS)
    joint("thumb_ip_joint", "revolute", "thumb_proximal", "thumb_distal", (0, 0, l2),
          axis=(-1, 0, 0), lim=(0.0, 1.2, 1.0, PI))
    capsule_link("thumb_distal", 0.008, l3, THUMB_RADIUS, tip=True)
    joint("thumb_tip_fixed_joint", "fixed", "thumb_distal", "thumb_tip", (0, 0, l3))
    point_link("thumb_tip")


def snap(x):
    """x with rounding residue of sin/cos (below 1e-12) set to zero."""
    return 0.0 if abs(x) < 1e-12 else x


def capsule_between(radius, p, q):
    """A capsule collider whose axis runs from point p to point q."""
    u = [b - a for a, b in zip(p, q)]
    length = math.sqrt(sum(x * x for x in u))
    pitch = math.atan2(math.hypot(u[0], u[1]), u[2])
    yaw = math.atan2(u[1], u[0]) if math.hypot(u[0], u[1]) > 1e-12 else 0.0
    centre = [(a + b) / 2 for a, b in zip(p, q)]
    collision(f'<capsule radius="{f(radius)}" length="{f(length)}"/>', centre, (0, pitch, yaw))


def panda_link(i, mass, com):
    link_open(f"panda_link{i}")
    ixx, iyy, izz = cyl_inertia(mass, 0.06, 0.2)
    inertial(mass, com, ixx, iyy, izz)
    for shape in PANDA_SHAPES[i]:
        if shape[0] == "c":
            capsule_between(shape[1], shape[2], shape[3])
        else:
            collision(f'<cylinder radius="{f(shape[1])}" length="{f(shape[2])}"/>', shape[3])
    link_close()


def panda_arm():
    """The Panda from panda_link0 to its flange panda_link8 (massless, like tool0)."""
    panda_link(0, PANDA_BASE_MASS, (-0.025, 0, 0.06))
    for i in range(7):
        a, d, alpha = PANDA_A[i], PANDA_D[i], PANDA_ALPHA[i]
        lo, hi = PANDA_LIMIT[i]
        # Rx(alpha) Tx(a) Tz(d) = T(Rx(alpha) (a, 0, d)) Rx(alpha)
        joint(f"panda_joint{i + 1}", "revolute", f"panda_link{i}", f"panda_link{i + 1}",
              (a, snap(-math.sin(alpha) * d), snap(math.cos(alpha) * d)), (alpha, 0, 0), axis=(0, 0, 1),
              lim=(lo, hi, PANDA_EFFORT[i], PANDA_VELOCITY[i]))
        panda_link(i + 1, PANDA_MASS[i], PANDA_COM[i])
    joint("panda_joint8", "fixed", "panda_link7", "panda_link8", (0, 0, PANDA_FLANGE))
    point_link("panda_link8")


def franka_hand():
    """The Franka Hand on panda_link8: two fingers sliding apart along the hand's y."""
    joint("panda_hand_joint", "fixed", "panda_link8", "panda_hand", (0, 0, 0), (0, 0, HAND_TURN))
    link_open("panda_hand")
    m = 0.73
    ixx, iyy, izz = box_inertia(m, *HAND_BOX)
    inertial(m, (0, 0, HAND_BOX[2] / 2), ixx, iyy, izz)
    collision(f'<box size="{vec(HAND_BOX)}"/>', (0, 0, HAND_BOX[2] / 2))
    link_close()
    for k, side, sign in ((1, "left", 1.0), (2, "right", -1.0)):
        mimic = None if k == 1 else ("panda_finger_joint1", 1.0)
        joint(f"panda_finger_joint{k}", "prismatic", "panda_hand", f"panda_{side}finger",
              (0, 0, FINGER_BASE), axis=(0, sign, 0), lim=(0.0, FINGER_TRAVEL, 100.0, 0.2),
              mimic=mimic)
        link_open(f"panda_{side}finger")
        m = 0.015
        centre = (0, sign * FINGER_BOX[1] / 2, FINGER_BOX[2] / 2)
        ixx, iyy, izz = box_inertia(m, *FINGER_BOX)
        inertial(m, centre, ixx, iyy, izz)
        collision(f'<box size="{vec(FINGER_BOX)}"/>', centre)
        link_close()
    joint("panda_hand_tcp_joint", "fixed", "panda_hand", "panda_hand_tcp", (0, 0, TCP))
    point_link("panda_hand_tcp")


begin("ur5_adapt_hand")
ur5_arm()
adapt_hand("tool0")
finish("assets/ur5_adapt_hand.urdf")

begin("franka")
panda_arm()
franka_hand()
finish("assets/franka.urdf")

begin("franka_adapt_hand")
panda_arm()
adapt_hand("panda_link8")
finish("assets/franka_adapt_hand.urdf")
