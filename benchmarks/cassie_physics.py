"""Evidence for Cassie's timestep, integrator and loop-closure stiffness (CPU MuJoCo C).

Every candidate (timestep, integrator, solver iterations, connect solref) runs four scenes under
the env's PD law (P = 100, 100, 88, 96, 50 and D = 10, 10, 8, 9.6, 5 per leg; motor torque limits
with the linear torque-speed curve; targets = home pose + the env's gravity-compensating offsets):

* ``gantry``: the pelvis on a vertical slide (x, y and attitude held, height free, so the legs carry
  the whole weight through the springs and the closed chains), PD at the stand targets, 10 s.
  Settled height, its drift over the last 9 s, the largest connect violation |anchor1 - anchor2|,
  the leg load (sum of foot normal forces) and whether everything stayed finite.
* ``free``: the same on the free-floating robot. PD at fixed targets cannot balance Cassie (the
  ankle PD is softer than the gravity toppling stiffness), so the robot falls after a while; the
  time to fall (tilt > 20 deg or pelvis below 0.8 m) and the pelvis trajectory error against the
  reference over the first 1.5 s say whether the fall is the same physics at every timestep.
* ``march``: the pelvis welded at the home height while both legs follow an open-loop stepping
  pattern (0.8 s cycle, legs half a cycle apart) for 4 s, the feet striking and leaving the
  floor. RMS joint-angle error (motors and passive shin/tarsus/heel springs) and RMS foot-force
  error against the reference, and the connect violation under these loads.
* ``drop``: the gantry robot released 5 cm above its home height; peak leg load (largest sum of
  foot normal forces over all physics steps) and the height trajectory error against the
  reference over 1 s.

The reference is the first candidate (2 kHz, Euler, 100 solver iterations), the paper's rate.

    PYTHONPATH=. python benchmarks/cassie_physics.py [--out results.json] [--mjx]

``--mjx`` also holds the stand targets on the free robot for 2 s in MJX (float32) with the env's
own physics settings and reports the pelvis height range.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import mujoco
import numpy as np

from envs import cassie as _env  # the env's own offsets and motor law (pd_torque)

XML = os.path.join(os.path.dirname(__file__), "..", "envs", "xmls", "cassie.xml")

NO_LOAD_RPM = _env.NO_LOAD_RPM.astype(float)
STAND_OFFSET = _env.STAND_OFFSET.astype(float)
pd_torque = _env.pd_torque
INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER,
               "implicitfast": mujoco.mjtIntegrator.mjINT_IMPLICITFAST}
MOTOR_JOINTS = [f"{s}-{j}" for s in ("left", "right")
                for j in ("hip-roll", "hip-yaw", "hip-pitch", "knee", "foot")]
PASSIVE_JOINTS = [f"{s}-{j}" for s in ("left", "right") for j in ("shin", "tarsus", "heel-spring")]
# (timestep s, integrator, solver iterations, line-search iterations, connect solref timeconst s)
CANDIDATES = [
    (0.0005, "euler", 100, 50, 0.005),  # reference
    (0.0005, "euler", 100, 50, 0.02),
    (0.001, "euler", 100, 50, 0.005),
    (0.001, "implicitfast", 100, 50, 0.005),
    (0.00125, "implicitfast", 100, 50, 0.005),
    (0.0025, "euler", 100, 50, 0.005),
    (0.0025, "implicitfast", 100, 50, 0.005),
    (0.0025, "implicitfast", 4, 8, 0.005),
    (0.0025, "euler", 4, 8, 0.005),  # the env's setting
    (0.0025, "implicitfast", 2, 4, 0.005),
    (0.0025, "implicitfast", 1, 4, 0.005),
    (0.005, "implicitfast", 100, 50, 0.01),
]


def build(dt, integrator, iterations, ls_iterations, solref_tc, pelvis="free", drop_pairs=()):
    """Compile the env's MJCF with these settings; pelvis: 'free', 'fixed' or 'gantry' (z slide);
    ``drop_pairs``: names of contact pairs to delete."""
    spec = mujoco.MjSpec.from_file(XML)
    for p in [p for p in spec.pairs if p.name in drop_pairs]:
        spec.delete(p)
    spec.option.timestep = dt
    spec.option.integrator = INTEGRATORS[integrator]
    spec.option.iterations = iterations
    spec.option.ls_iterations = ls_iterations
    if pelvis != "free":
        body = spec.body("cassie-pelvis")
        spec.delete(body.first_joint())
        spec.delete(spec.key("home"))
        if pelvis == "gantry":
            body.add_joint(name="gantry", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1])
    m = spec.compile()
    m.eq_solref[:, 0] = solref_tc  # the MJCF's is 0.005; candidates may override it
    return m


HOME = mujoco.MjModel.from_xml_path(XML).key("home").qpos.copy()


def set_home(m, d, pelvis, lift=0.0):
    if pelvis == "free":
        d.qpos[:] = HOME
        d.qpos[2] += lift
    elif pelvis == "fixed":
        d.qpos[:] = HOME[7:]
        m.body_pos[m.body("cassie-pelvis").id] = HOME[0:3]
    else:  # gantry: slide coordinate is relative to the body's MJCF height
        d.qpos[0] = HOME[2] + lift - m.body_pos[m.body("cassie-pelvis").id][2]
        d.qpos[1:] = HOME[7:]
    mujoco.mj_forward(m, d)


class PD:
    """The env's PD law on a CPU model: joint-side gains, motor-side ctrl, torque-speed limit."""

    def __init__(self, m):
        self.qadr = np.array([m.jnt_qposadr[m.joint(n).id] for n in MOTOR_JOINTS])
        self.vadr = np.array([m.jnt_dofadr[m.joint(n).id] for n in MOTOR_JOINTS])
        self.gear = m.actuator_gear[:, 0].copy()
        self.limit = m.actuator_ctrlrange[:, 1].copy()
        self.omega0 = NO_LOAD_RPM * 2 * np.pi / 60

    def ctrl(self, d, target):
        return pd_torque(np, d.qpos[self.qadr], d.qvel[self.vadr], target, self.gear, self.limit,
                         self.omega0, speed_limit=True)


def connect_violation(m, d):
    worst = 0.0
    for i in range(m.neq):
        b1, b2 = m.eq_obj1id[i], m.eq_obj2id[i]
        p1 = d.xpos[b1] + d.xmat[b1].reshape(3, 3) @ m.eq_data[i, 0:3]
        p2 = d.xpos[b2] + d.xmat[b2].reshape(3, 3) @ m.eq_data[i, 3:6]
        worst = max(worst, float(np.linalg.norm(p1 - p2)))
    return worst


def foot_forces(m, d):
    """Normal force of each foot on the floor (N); leg-leg contacts of a foot are left out."""
    out, f6 = np.zeros(2), np.zeros(6)
    feet = (m.geom("left-foot").id, m.geom("right-foot").id)
    floor = m.geom("floor").id
    for i in range(d.ncon):
        c = d.contact[i]
        if floor not in (c.geom1, c.geom2):
            continue
        for k, g in enumerate(feet):
            if g in (c.geom1, c.geom2):
                mujoco.mj_contactForce(m, d, i, f6)
                out[k] += f6[0]
    return out


def simulate(cand, pelvis, seconds, targets_fn, lift=0.0, record_dt=0.005, stop_fn=None, peak=False):
    """Run one scene; returns per-record arrays and per-step extremes."""
    dt = cand[0]
    m = build(*cand, pelvis=pelvis)
    d = mujoco.MjData(m)
    set_home(m, d, pelvis, lift)
    pd = PD(m)
    home = d.qpos[pd.qadr].copy()
    names = MOTOR_JOINTS + PASSIVE_JOINTS
    qadr = np.array([m.jnt_qposadr[m.joint(nm).id] for nm in names])
    every = max(int(round(record_dt / dt)), 1)
    rec = dict(t=[], z=[], xy=[], q=[], f=[], viol=[])
    finite, stopped, qvmax, load_peak = True, None, 0.0, 0.0
    t0 = time.perf_counter()
    n = int(round(seconds / dt))
    for k in range(n):
        d.ctrl[:] = pd.ctrl(d, targets_fn(k * dt, home))
        mujoco.mj_step(m, d)
        # MuJoCo resets the state itself after a bad acceleration; count that as divergence
        if (d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0
                or not (np.isfinite(d.qpos).all() and np.isfinite(d.qvel).all())):
            finite = False
            break
        if peak:
            load_peak = max(load_peak, float(foot_forces(m, d).sum()))
        qvmax = max(qvmax, float(np.abs(d.qvel).max()))
        if (k + 1) % every == 0:
            pel = m.body("cassie-pelvis").id
            rec["t"].append(d.time)
            rec["z"].append(d.xpos[pel][2])
            rec["xy"].append(d.xpos[pel][:2].copy())
            rec["q"].append(d.qpos[qadr].copy())
            rec["f"].append(foot_forces(m, d))
            rec["viol"].append(connect_violation(m, d))
        if stop_fn is not None and stopped is None and stop_fn(m, d):
            stopped = d.time
    wall = time.perf_counter() - t0
    out = {k: np.array(v) for k, v in rec.items()}
    out.update(finite=finite, stopped=stopped, qvel_abs_max=qvmax, load_peak=load_peak,
               us_per_step=1e6 * wall / max(k + 1, 1))
    return out


def stand_targets(t, home):
    return home + STAND_OFFSET


def march_targets(t, home):
    """Open-loop stepping: hip pitch swings, knee and foot flex in swing, legs half a cycle apart."""
    target = home.copy()
    for leg, offset in ((0, 0.0), (1, 0.5)):
        s = np.sin(2 * np.pi * (t / 0.8 + offset))
        lift = max(s, 0.0)
        target[5 * leg + 2] += 0.25 * s
        target[5 * leg + 3] -= 0.5 * lift
        target[5 * leg + 4] -= 0.4 * lift
    return target


def single_support(stance_knee_action: float, seconds: float = 3.0, cand=(0.0025, "euler", 4, 8, 0.005)):
    """One leg carries the robot: on the gantry (pelvis on a vertical slide), the left leg is lifted
    (hip pitch and knee actions +1 and -1) while the right knee gets ``stance_knee_action``; the
    targets are the env's (stand + action_scale * action, not clipped to the joint ranges).
    Returns the pelvis height (last and lowest), the right knee angle and the feet's loads."""
    m = build(*cand, pelvis="gantry")
    d = mujoco.MjData(m)
    set_home(m, d, "gantry")
    pd = PD(m)
    scale = np.tile(np.asarray(_env.CassieConfig().action_scale), 2)
    action = np.zeros(10)
    action[2], action[3], action[8] = 1.0, -1.0, stance_knee_action
    target = d.qpos[pd.qadr] + STAND_OFFSET + scale * action
    pel, zs = m.body("cassie-pelvis").id, []
    for _ in range(int(round(seconds / cand[0]))):
        d.ctrl[:] = pd.ctrl(d, target)
        mujoco.mj_step(m, d)
        zs.append(float(d.xpos[pel][2]))
    f = foot_forces(m, d)
    return dict(pelvis_z_m=zs[-1], pelvis_z_min_m=min(zs), right_knee_rad=float(d.qpos[pd.qadr][8]),
                left_foot_N=float(f[0]), right_foot_N=float(f[1]),
                weight_N=float(m.body_mass.sum() * -m.opt.gravity[2]))


LEG_PAIRS = {"feet": ("left-foot", "right-foot"), "left-foot-right-tarsus": ("left-foot", "right-tarsus"),
             "right-foot-left-tarsus": ("right-foot", "left-tarsus"), "tarsi": ("left-tarsus", "right-tarsus"),
             "shins": ("left-shin", "right-shin")}  # the MJCF's leg-leg pairs: name -> geoms


def legs_cross(leg_contacts: bool = True, seconds: float = 1.0, cand=(0.0025, "euler", 4, 8, 0.005)):
    """The legs driven into each other: pelvis fixed 0.5 m above home, both hip rolls and yaws at
    action -1 (inward), env targets. Returns the deepest penetration (m, negative) of each leg-leg
    geom pair over the run, with the model's leg-leg contact pairs or with them deleted."""
    m = build(*cand, pelvis="fixed", drop_pairs=() if leg_contacts else tuple(LEG_PAIRS))
    d = mujoco.MjData(m)
    set_home(m, d, "fixed")
    m.body_pos[m.body("cassie-pelvis").id][2] += 0.5
    mujoco.mj_forward(m, d)
    pd = PD(m)
    scale = np.tile(np.asarray(_env.CassieConfig().action_scale), 2)
    action = np.zeros(10)
    action[[0, 1]], action[[5, 6]] = -1.0, 1.0  # left roll/yaw -, right +: towards each other
    target = d.qpos[pd.qadr] + STAND_OFFSET + scale * action
    ids = {k: (m.geom(a).id, m.geom(b).id) for k, (a, b) in LEG_PAIRS.items()}
    worst = dict.fromkeys(ids, np.inf)
    for _ in range(int(round(seconds / cand[0]))):
        d.ctrl[:] = pd.ctrl(d, target)
        mujoco.mj_step(m, d)
        for k, (g1, g2) in ids.items():
            worst[k] = min(worst[k], mujoco.mj_geomDistance(m, d, g1, g2, 0.5, None))
    return {k: float(v) for k, v in worst.items()}


def fallen(m, d):
    pel = m.body("cassie-pelvis").id
    return d.xmat[pel][8] < np.cos(np.radians(20)) or d.xpos[pel][2] < 0.8


def rms(a, b, until=None):
    k = min(len(a), len(b)) if until is None else min(len(a), len(b), until)
    diff = (a[:k] - b[:k]).reshape(k, -1)
    return float(np.sqrt(np.mean(np.sum(diff ** 2, -1) / diff.shape[1]))) if k else float("nan")


def evaluate(cand):
    """Run the four scenes for one candidate: (summary row, trajectories) or ({'diverged'}, None)."""
    gantry = simulate(cand, "gantry", 10.0, stand_targets)
    free = simulate(cand, "free", 3.0, stand_targets, stop_fn=fallen)
    march = simulate(cand, "fixed", 4.0, march_targets)
    drop = simulate(cand, "gantry", 1.0, stand_targets, lift=0.05, peak=True)
    for name, scene in (("gantry", gantry), ("free", free), ("march", march), ("drop", drop)):
        if not scene["finite"] or len(scene["t"]) < 2:
            return dict(diverged=name), None
    settled = gantry["t"] >= 1.0
    z = gantry["z"][settled]
    row = dict(
        gantry=dict(z_settled=float(z.mean()), z_drift_m=float(z[-1] - z[0]), z_std_m=float(z.std()),
                    leg_load_N=float(gantry["f"][settled].sum(-1).mean()),
                    connect_violation_max_m=float(gantry["viol"].max()),
                    connect_violation_settled_m=float(gantry["viol"][settled].max()),
                    qvel_abs_max=gantry["qvel_abs_max"], us_per_step=gantry["us_per_step"]),
        free=dict(time_to_fall_s=free["stopped"]),
        march=dict(connect_violation_max_m=float(march["viol"].max()), force_peak_N=float(march["f"].max())),
        drop=dict(load_peak_N=drop["load_peak"], connect_violation_max_m=float(drop["viol"].max())),
    )
    return row, dict(free=free, march=march, drop=drop)


def add_errors(row, traj, ref):
    """Trajectory errors of one candidate against the reference's trajectories."""
    until = int(1.5 / 0.005)
    row["free"]["pelvis_xyz_rms_err_m_first_1.5s"] = rms(
        np.c_[traj["free"]["xy"], traj["free"]["z"]], np.c_[ref["free"]["xy"], ref["free"]["z"]], until)
    row["march"]["q_rms_err_rad"] = rms(traj["march"]["q"], ref["march"]["q"])
    row["march"]["force_rms_err_N"] = rms(traj["march"]["f"], ref["march"]["f"])
    row["drop"]["z_rms_err_m"] = rms(traj["drop"]["z"], ref["drop"]["z"])


def print_row(cand, row):
    dt, integ, it, ls, tc = cand
    head = f"{dt:7.5f} {integ[:6]:>6} {it:3d} {tc:5.3f} |"
    if "diverged" in row:
        print(f"{head} diverged (non-finite state) in {row['diverged']}", flush=True)
        return
    g, fr, mr, dr = row["gantry"], row["free"], row["march"], row["drop"]
    print(f"{head} {g['z_settled']:13.4f} {1e3 * g['z_drift_m']:6.2f}mm "
          f"{1e3 * g['connect_violation_settled_m']:4.2f}mm {g['leg_load_N']:5.0f} {g['us_per_step']:5.0f} | "
          f"{fr['time_to_fall_s'] or float('nan'):9.2f} {fr['pelvis_xyz_rms_err_m_first_1.5s']:6.4f} | "
          f"{mr['q_rms_err_rad']:12.4f} {mr['force_rms_err_N']:6.1f} "
          f"{1e3 * mr['connect_violation_max_m']:4.2f}mm | {dr['load_peak_N']:9.0f} {dr['z_rms_err_m']:6.4f}",
          flush=True)


def mjx_stand(seconds: float = 2.0):
    """Stand targets on the free robot in MJX float32 with the env's settings (pelvis height range)."""
    import jax
    import jax.numpy as jnp

    import envs

    env = envs.make("cassie")
    state = env.eval_reset(jax.random.PRNGKey(0), jnp.zeros(3))
    n = int(round(seconds / env.dt))
    zero = jnp.zeros(env.action_size)

    m = env.mjx_model

    def body(s, _):
        s = env.step(s, zero)
        d = s.pipeline_state
        w, x, y, _ = d.qpos[3:7]
        p1 = d.xpos[m.eq_obj1id] + jnp.einsum("nij,nj->ni", d.xmat[m.eq_obj1id], m.eq_data[:, 0:3])
        p2 = d.xpos[m.eq_obj2id] + jnp.einsum("nij,nj->ni", d.xmat[m.eq_obj2id], m.eq_data[:, 3:6])
        return s, (d.qpos[2], 1 - 2 * (x * x + y * y), jnp.linalg.norm(p1 - p2, axis=-1).max())

    t0 = time.perf_counter()
    compiled = jax.jit(lambda s: jax.lax.scan(body, s, None, length=n)).lower(state).compile()
    t1 = time.perf_counter()
    _, (z, up, viol) = jax.block_until_ready(compiled(state))
    t2 = time.perf_counter()
    z, up, viol = np.asarray(z), np.asarray(up), np.asarray(viol)
    opt = env.mj_model.opt
    return dict(physics_dt=env.physics_dt, integrator=mujoco.mjtIntegrator(opt.integrator).name,
                iterations=int(opt.iterations), ls_iterations=int(opt.ls_iterations), seconds=seconds,
                z_start=float(env.home_qpos[2]), z_min=float(z.min()), z_max=float(z.max()),
                z_end=float(z[-1]), z_range_after_0p25s=float(z[10:].max() - z[10:].min()),
                tilt_max_deg=float(np.degrees(np.arccos(np.clip(up.min(), -1, 1)))),
                connect_violation_max_m=float(viol.max()), finite=bool(np.isfinite(z).all()),
                compile_s=t1 - t0, run_s=t2 - t1)


def main():
    # Diverging candidates make MuJoCo warn; we detect that from d.warning, so keep the warnings
    # on stdout instead of MuJoCo's default MUJOCO_LOG.TXT in the working directory.
    mujoco.set_mju_user_warning(lambda msg: print(f"  (MuJoCo warning: {msg})"))
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=None, help="write the numbers as JSON here")
    p.add_argument("--mjx", action="store_true", help="also run the MJX float32 stand")
    p.add_argument("--skip-cpu", action="store_true", help="only the MJX stand")
    args = p.parse_args()
    out = {}
    if not args.skip_cpu:
        print(f"{'dt':>7} {'integ':>6} {'it':>3} {'tc':>5} | gantry: {'z':>6} {'drift':>7} {'viol':>6} "
              f"{'load':>5} {'us/st':>5} | fall {'t':>5} {'err':>6} | march {'q err':>6} {'F err':>6} "
              f"{'viol':>6} | drop {'peak':>5} {'z err':>6}")
        ref = None
        for cand in CANDIDATES:
            row, traj = evaluate(cand)
            ref = traj if ref is None else ref
            if traj is not None:
                add_errors(row, traj, ref)
            out["dt={} {} it={}/{} tc={}".format(*cand)] = row
            print_row(cand, row)
    if args.mjx:
        out["mjx_stand"] = mjx_stand()
        print("mjx stand:", json.dumps(out["mjx_stand"]))
    if args.out:
        from benchmarks.common import write

        write(args.out, out)


if __name__ == "__main__":
    main()
