#!/usr/bin/env python3
"""VADF ARX5 sidecar: owns the arm's controller and serves it over loopback TCP.

Protocol (version PROTOCOL_VERSION): one JSON object per line in each
direction, request then reply. The first request on a connection must be
`hello` with the client's protocol version and a role (`control`: the one
connection that may command the arm; `observer`: read-only, any number).
Replies are `{"ok": true, ...}` or `{"ok": false, "error": {"code", "message"}}`.

Ops: hello, get_state, heartbeat, joint_cmd, eef_cmd, gripper, reset_to_home,
damping, stop, and (sim backend only) sim_fault.

Backends:
  hardware  the real arm through arx5_interface.Arx5JointController on a CAN
            interface (SocketCAN `can0` or an EtherCAT-CAN adapter `en*`).
  sim       no hardware: joint-level integration at the SDK controller rate
            (controller_dt) under the SDK's own RobotConfig limits, with
            arx5_interface.Arx5Solver kinematics from the URDF in the wheel.

Both backends take Cartesian commands through Arx5Solver inverse kinematics
here, so joint and Cartesian commands pass the same joint-level safety checks.

Safety, independent of the client: non-finite values are refused; targets are
clipped to the joint position and gripper limits and capped per command
(--max-joint-step, --max-gripper-step, --max-eef-step-m/-rad); the SDK (or the
simulation) additionally limits joint and gripper velocity. A watchdog puts
the arm into damping when the controlling client is silent for --watchdog-ms
(at most 200 ms); damping also follows the control connection closing,
SIGINT/SIGTERM, stdin closing (--exit-on-stdin-eof) and `stop`. An SDK
emergency (repeated over-current, bad readings) is reported as mode
`emergency`; commands are then refused until the sidecar is restarted.

The sidecar prints exactly one line `VADF_ARX5_READY port=<port>` on stdout
once it listens; everything else it prints is log output.
"""

import argparse
import json
import math
import os
import signal
import socket
import sys
import threading
import time

import numpy as np

PROTOCOL_VERSION = 1
SIDECAR_VERSION = "0.1.0"
MAX_WATCHDOG_MS = 200.0
READY_PREFIX = "VADF_ARX5_READY"


def log(msg):
    print(f"[arx5-sidecar] {msg}", file=sys.stderr, flush=True)


def sdk_version():
    try:
        from importlib.metadata import version

        return version("arx5-interface")
    except Exception:  # pragma: no cover - metadata missing in a source build
        return "unknown"


class ProtocolError(Exception):
    """An error reply: a machine-readable code and a message for people."""

    def __init__(self, code, message):
        super().__init__(message)
        self.code = code
        self.message = message


def as_vector(msg, key, n):
    """Reads `msg[key]` as n finite floats or raises a ProtocolError naming the key."""
    if key not in msg:
        raise ProtocolError("bad_request", f"missing `{key}` (expected {n} numbers)")
    v = msg[key]
    if not isinstance(v, list) or len(v) != n:
        found = f"{len(v)} values" if isinstance(v, list) else type(v).__name__
        raise ProtocolError("bad_request", f"`{key}`: expected {n} numbers, found {found}")
    out = []
    for i, x in enumerate(v):
        if isinstance(x, bool) or not isinstance(x, (int, float)):
            raise ProtocolError("bad_request", f"`{key}[{i}]`: expected a number, found {x!r}")
        if not math.isfinite(x):
            raise ProtocolError("not_finite", f"`{key}[{i}]` is {x}; NaN and infinity are refused")
        out.append(float(x))
    return np.array(out, dtype=np.float64)


def as_scalar(msg, key):
    v = msg[key]
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ProtocolError("bad_request", f"`{key}`: expected a number, found {v!r}")
    if not math.isfinite(v):
        raise ProtocolError("not_finite", f"`{key}` is {v}; NaN and infinity are refused")
    return float(v)


def cap_step(target, reference, max_step):
    """Limits |target - reference| per element to max_step; returns (value, capped)."""
    delta = np.clip(target - reference, -max_step, max_step)
    out = reference + delta
    return out, bool(np.any(np.abs(out - target) > 1e-12))


def wrap_angle(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


class Kinematics:
    """Limits and kinematics from the SDK's own robot configuration."""

    def __init__(self, arx5, model):
        self.robot_config = arx5.RobotConfigFactory.get_instance().get_config(model)
        self.controller_config = arx5.ControllerConfigFactory.get_instance().get_config(
            "joint_controller", self.robot_config.joint_dof
        )
        rc = self.robot_config
        self.dof = int(rc.joint_dof)
        self.pos_min = np.array(rc.joint_pos_min, dtype=np.float64)
        self.pos_max = np.array(rc.joint_pos_max, dtype=np.float64)
        self.vel_max = np.array(rc.joint_vel_max, dtype=np.float64)
        self.torque_max = np.array(rc.joint_torque_max, dtype=np.float64)
        self.ee_vel_max = np.array(rc.ee_vel_max, dtype=np.float64)
        self.gripper_width = float(rc.gripper_width)
        self.gripper_vel_max = float(rc.gripper_vel_max)
        self.dt = float(self.controller_config.controller_dt)
        self.solver = arx5.Arx5Solver(
            rc.urdf_path,
            rc.joint_dof,
            rc.joint_pos_min,
            rc.joint_pos_max,
            rc.base_link_name,
            rc.eef_link_name,
            rc.gravity_vector,
        )
        self.home_joint_pos = np.zeros(self.dof)
        self.home_pose = np.array(self.solver.forward_kinematics(self.home_joint_pos))

    def fk(self, q):
        return np.array(self.solver.forward_kinematics(np.asarray(q, dtype=np.float64)))

    def ik(self, pose, seed):
        status, q = self.solver.inverse_kinematics(np.asarray(pose, dtype=np.float64), seed)
        return int(status), np.array(q), self.solver.get_ik_status_name(int(status))

    def gravity_torque(self, q):
        z = np.zeros(self.dof)
        return np.array(self.solver.inverse_dynamics(np.asarray(q, dtype=np.float64), z, z))

    def limits(self):
        return {
            "joint_pos_min": self.pos_min.tolist(),
            "joint_pos_max": self.pos_max.tolist(),
            "joint_vel_max": self.vel_max.tolist(),
            "joint_torque_max": self.torque_max.tolist(),
            "ee_vel_max": self.ee_vel_max.tolist(),
            "gripper_width": self.gripper_width,
            "gripper_vel_max": self.gripper_vel_max,
        }


class SimBackend:
    """Joint-level simulation at the controller rate under the SDK's limits.

    Between commands the target is constant, so the state after n controller
    ticks of rate-limited tracking (|Δq| ≤ vel_max·dt per tick, positions in
    [pos_min, pos_max]) has a closed form: it is computed exactly, tick
    quantised, whenever the state is read. Damping stops the arm where it is
    (the simulated arm has no gravity sag).
    """

    name = "sim"

    def __init__(self, kin, initial_joint_pos, initial_gripper):
        self.kin = kin
        self.t0 = time.monotonic()
        self.tick = 0
        self.pos = np.clip(np.array(initial_joint_pos, dtype=np.float64), kin.pos_min, kin.pos_max)
        self.vel = np.zeros(kin.dof)
        self.gripper = float(np.clip(initial_gripper, 0.0, kin.gripper_width))
        self.gripper_vel = 0.0
        self.target = self.pos.copy()
        self.gripper_target = self.gripper
        self.kp_on = False
        self.emergency = False

    def _now_tick(self):
        return int((time.monotonic() - self.t0) / self.kin.dt)

    def _advance(self):
        now = self._now_tick()
        n = now - self.tick
        if n <= 0:
            return
        self.tick = now
        if not self.kp_on:
            self.vel[:] = 0.0
            self.gripper_vel = 0.0
            return
        dt = self.kin.dt
        target = np.clip(self.target, self.kin.pos_min, self.kin.pos_max)
        step = self.kin.vel_max * dt
        before = self.pos + np.clip(target - self.pos, -step * (n - 1), step * (n - 1))
        after = self.pos + np.clip(target - self.pos, -step * n, step * n)
        self.vel = (after - before) / dt
        self.pos = after
        g_target = min(max(self.gripper_target, 0.0), self.kin.gripper_width)
        g_step = self.kin.gripper_vel_max * dt
        g_before = self.gripper + float(np.clip(g_target - self.gripper, -g_step * (n - 1), g_step * (n - 1)))
        g_after = self.gripper + float(np.clip(g_target - self.gripper, -g_step * n, g_step * n))
        self.gripper_vel = (g_after - g_before) / dt
        self.gripper = g_after

    def joint_state(self):
        self._advance()
        torque = self.kin.gravity_torque(self.pos) if self.kp_on else np.zeros(self.kin.dof)
        return self.pos.copy(), self.vel.copy(), torque, self.gripper, self.gripper_vel

    def set_target(self, pos, gripper):
        self._advance()
        self.target = np.array(pos, dtype=np.float64)
        self.gripper_target = float(gripper)

    def enable(self, gain_scale):
        self._advance()
        self.target = self.pos.copy()
        self.gripper_target = self.gripper
        self.kp_on = True

    def reset_to_home(self, gain_scale, timeout_s):
        """Drives to the home pose at the velocity limits and waits until there."""
        self.enable(gain_scale)
        self.set_target(self.kin.home_joint_pos, 0.0)
        deadline = time.monotonic() + timeout_s
        while True:
            pos, _, _, g, _ = self.joint_state()
            if np.max(np.abs(pos - self.kin.home_joint_pos)) < 1e-9 and abs(g) < 1e-9:
                return
            if time.monotonic() > deadline:
                raise ProtocolError("backend", f"reset_to_home did not reach home within {timeout_s} s")
            time.sleep(0.005)

    def set_damping(self):
        self._advance()
        self.kp_on = False
        self.vel[:] = 0.0
        self.target = self.pos.copy()

    def in_emergency(self):
        return self.emergency

    def fault(self):
        """Simulates the SDK's emergency state: damping, forever."""
        self.set_damping()
        self.emergency = True

    def close(self):
        self.set_damping()


class HardwareBackend:
    """The real arm through Arx5JointController (background loop in the SDK)."""

    name = "hardware"

    def __init__(self, arx5, kin, interface):
        self.arx5 = arx5
        self.kin = kin
        log(f"opening {kin.robot_config.robot_model} on {interface}")
        self.ctrl = arx5.Arx5JointController(kin.robot_config, kin.controller_config, interface)
        self.enabled = False
        self.default_kp = np.array(kin.controller_config.default_kp, dtype=np.float64)
        self.default_kd = np.array(kin.controller_config.default_kd, dtype=np.float64)

    def joint_state(self):
        js = self.ctrl.get_joint_state()
        return (
            np.array(js.pos()),
            np.array(js.vel()),
            np.array(js.torque()),
            float(js.gripper_pos),
            float(js.gripper_vel),
        )

    def set_target(self, pos, gripper):
        d = self.kin.dof
        cmd = self.arx5.JointState(np.asarray(pos, dtype=np.float64), np.zeros(d), np.zeros(d), float(gripper))
        self.ctrl.set_joint_cmd(cmd)

    def _gain(self, gain_scale):
        cc = self.kin.controller_config
        return self.arx5.Gain(
            self.default_kp * gain_scale,
            self.default_kd,
            float(cc.default_gripper_kp) * gain_scale,
            float(cc.default_gripper_kd),
        )

    def enable(self, gain_scale):
        # After damping the SDK holds its command at the measured state, so
        # raising kp from zero does not jump (the SDK refuses it otherwise).
        self.ctrl.set_gain(self._gain(gain_scale))
        self.enabled = True

    def reset_to_home(self, gain_scale, timeout_s):
        gain = self.ctrl.get_gain()
        if not np.any(np.array(gain.kp()) > 0):
            self.ctrl.set_to_damping()
            self.ctrl.set_gain(self._gain(gain_scale))
        self.ctrl.reset_to_home()
        self.enabled = True

    def set_damping(self):
        self.ctrl.set_to_damping()
        self.enabled = False

    def in_emergency(self):
        # The SDK's emergency loop forces kp = 0 and kd[1] = 3 × default; we
        # only ever damp with the default kd, so that signature is the SDK's.
        gain = self.ctrl.get_gain()
        kp = np.array(gain.kp())
        kd = np.array(gain.kd())
        if np.any(kp > 0) or self.kin.dof < 2:
            return False
        return bool(kd[1] > 2.0 * self.default_kd[1] + 1e-9) or self.enabled

    def fault(self):
        raise ProtocolError("bad_request", "sim_fault is only available on the sim backend")

    def close(self):
        try:
            self.ctrl.set_to_damping()
        finally:
            # The SDK's destructor holds damping for 2 s, then releases the motors.
            del self.ctrl


class Arm:
    """Backend + safety + watchdog, shared by all connections under one lock."""

    def __init__(self, args, arx5):
        self.args = args
        self.kin = Kinematics(arx5, args.model)
        d = self.kin.dof
        if args.backend == "sim":
            init = args.sim_initial_joint_pos if args.sim_initial_joint_pos is not None else [0.0] * d
            if len(init) != d:
                raise SystemExit(f"--sim-initial-joint-pos: expected {d} values, found {len(init)}")
            self.backend = SimBackend(self.kin, init, args.sim_initial_gripper)
        else:
            self.backend = HardwareBackend(arx5, self.kin, args.can)
        self.lock = threading.RLock()
        self.mode = "damping"
        self.reason = "startup"
        self.busy = False
        self.target = None
        self.gripper_target = 0.0
        self.last_cmd = time.monotonic()
        self.watchdog_s = args.watchdog_ms / 1000.0
        self.watchdog_fired = 0
        self.last_watchdog_silence_ms = None
        self.clip_count = 0
        self.controller = None  # id of the control connection
        self.stopping = threading.Event()

    # -- state ---------------------------------------------------------------
    def info(self):
        return {
            "protocol": PROTOCOL_VERSION,
            "sidecar": SIDECAR_VERSION,
            "sdk": "arx5-interface " + sdk_version(),
            "backend": self.backend.name,
            "robot_model": self.kin.robot_config.robot_model,
            "joint_dof": self.kin.dof,
            "controller_dt": self.kin.dt,
            "watchdog_ms": self.args.watchdog_ms,
            "max_joint_step": self.args.max_joint_step,
            "max_gripper_step": self.args.max_gripper_step,
            "max_eef_step_m": self.args.max_eef_step_m,
            "max_eef_step_rad": self.args.max_eef_step_rad,
            "gain_scale": self.args.gain_scale,
            "home_joint_pos": self.kin.home_joint_pos.tolist(),
            "home_pose": self.kin.home_pose.tolist(),
            "limits": self.kin.limits(),
        }

    def _check_emergency(self):
        if self.mode != "emergency" and self.backend.in_emergency():
            self.mode = "emergency"
            self.reason = "sdk emergency state (over-current or bad joint readings); restart the sidecar"
            self.target = None
            log("EMERGENCY: " + self.reason)

    def state(self):
        with self.lock:
            self._check_emergency()
            pos, vel, torque, g, gv = self.backend.joint_state()
            return {
                "mode": self.mode,
                "reason": self.reason,
                "joint_pos": pos.tolist(),
                "joint_vel": vel.tolist(),
                "joint_torque": torque.tolist(),
                "gripper_pos": g,
                "gripper_vel": gv,
                "eef_pose": self.kin.fk(pos).tolist(),
                "target": None if self.target is None else self.target.tolist(),
                "gripper_target": self.gripper_target,
                "last_cmd_age_ms": (time.monotonic() - self.last_cmd) * 1000.0,
                "watchdog_fired": self.watchdog_fired,
                "last_watchdog_silence_ms": self.last_watchdog_silence_ms,
                "clip_count": self.clip_count,
            }

    # -- safety --------------------------------------------------------------
    def _require_position_mode(self):
        self._check_emergency()
        if self.mode == "emergency":
            raise ProtocolError("emergency", f"the arm is in the SDK emergency state: {self.reason}")
        if self.mode != "position":
            raise ProtocolError(
                "damping",
                f"the arm is in damping ({self.reason}); send reset_to_home to re-enable it",
            )

    def _apply_joint(self, target, gripper):
        """Clips to limits, caps the per-command jump, commands the backend."""
        k = self.kin
        flags = []
        lim = np.clip(target, k.pos_min, k.pos_max)
        if np.any(lim != target):
            flags.append("joint_limit")
        capped, jumped = cap_step(lim, self.target, self.args.max_joint_step)
        if jumped:
            flags.append("joint_step")
        g = min(max(gripper, 0.0), k.gripper_width)
        if g != gripper:
            flags.append("gripper_limit")
        g2, gj = cap_step(np.array([g]), np.array([self.gripper_target]), self.args.max_gripper_step)
        if gj:
            flags.append("gripper_step")
        g2 = float(g2[0])
        self.backend.set_target(capped, g2)
        self.target = capped
        self.gripper_target = g2
        self.last_cmd = time.monotonic()
        if flags:
            self.clip_count += 1
        return {"applied": capped.tolist(), "gripper": g2, "clipped": flags}

    def joint_cmd(self, msg):
        d = self.kin.dof
        pos = as_vector(msg, "pos", d)
        gripper = as_scalar(msg, "gripper") if "gripper" in msg else None
        with self.lock:
            self._require_position_mode()
            return self._apply_joint(pos, self.gripper_target if gripper is None else gripper)

    def eef_cmd(self, msg):
        pose = as_vector(msg, "pose", 6)
        gripper = as_scalar(msg, "gripper") if "gripper" in msg else None
        with self.lock:
            self._require_position_mode()
            ref = self.kin.fk(self.target)
            delta = pose - ref
            delta[3:] = wrap_angle(delta[3:])
            flags = []
            cap = np.array([self.args.max_eef_step_m] * 3 + [self.args.max_eef_step_rad] * 3)
            cd = np.clip(delta, -cap, cap)
            if np.any(cd != delta):
                flags.append("eef_step")
            goal = ref + cd
            goal[3:] = wrap_angle(goal[3:])
            status, q, name = self.kin.ik(goal, self.target)
            # E_NOERROR (0) and E_DEGRADED (1) are solutions; anything else is not.
            if status not in (0, 1) or not np.all(np.isfinite(q)):
                self.last_cmd = time.monotonic()
                return {"ik": name, "applied": None, "clipped": flags + ["ik_failed"]}
            out = self._apply_joint(q, self.gripper_target if gripper is None else gripper)
            out["clipped"] = flags + out["clipped"]
            out["ik"] = name
            out["pose"] = self.kin.fk(out["applied"]).tolist()
            return out

    def gripper_cmd(self, msg):
        g = as_scalar(msg, "pos") if "pos" in msg else None
        if g is None:
            raise ProtocolError("bad_request", "missing `pos` (gripper opening in metres)")
        with self.lock:
            self._require_position_mode()
            return self._apply_joint(self.target.copy(), g)

    def heartbeat(self):
        with self.lock:
            self._check_emergency()
            if self.mode == "position":
                self.last_cmd = time.monotonic()
            return {"mode": self.mode}

    def reset_to_home(self):
        with self.lock:
            self._check_emergency()
            if self.mode == "emergency":
                raise ProtocolError("emergency", f"cannot reset: {self.reason}")
            self.busy = True
        try:
            self.backend.reset_to_home(self.args.gain_scale, self.args.reset_timeout_s)
        except ProtocolError:
            with self.lock:
                self.busy = False
                self._damp("reset failed")
            raise
        except Exception as e:
            with self.lock:
                self.busy = False
                self._damp("reset failed")
            raise ProtocolError("backend", f"reset_to_home failed: {e}")
        with self.lock:
            pos, _, _, g, _ = self.backend.joint_state()
            self.target = pos
            self.gripper_target = g
            self.backend.set_target(pos, g)
            self.mode = "position"
            self.reason = "reset_to_home"
            self.last_cmd = time.monotonic()
            self.busy = False
        return self.state()

    def _damp(self, reason):
        if self.mode == "emergency":
            return
        try:
            self.backend.set_damping()
        except Exception as e:  # the SDK refused: still report damping wanted
            log(f"set_to_damping failed: {e}")
        if self.mode != "damping":
            log(f"damping: {reason}")
        self.mode = "damping"
        self.reason = reason
        self.target = None

    def damping(self, reason):
        with self.lock:
            self._damp(reason)

    def fault(self):
        with self.lock:
            self.backend.fault()
            self._check_emergency()
            return {"mode": self.mode}

    def watchdog_loop(self):
        period = min(0.005, self.watchdog_s / 10.0)
        while not self.stopping.is_set():
            time.sleep(period)
            with self.lock:
                self._check_emergency()
                if self.mode == "position" and not self.busy:
                    silence = time.monotonic() - self.last_cmd
                    if silence > self.watchdog_s:
                        self.watchdog_fired += 1
                        self.last_watchdog_silence_ms = silence * 1000.0
                        self._damp(f"watchdog: no command for {silence * 1000.0:.0f} ms (limit {self.args.watchdog_ms:.0f} ms)")


class Connection(threading.Thread):
    counter = 0

    def __init__(self, server, sock):
        super().__init__(daemon=True)
        Connection.counter += 1
        self.cid = Connection.counter
        self.server = server
        self.sock = sock
        self.role = None

    def reply(self, obj):
        self.sock.sendall((json.dumps(obj) + "\n").encode())

    def run(self):
        arm = self.server.arm
        try:
            f = self.sock.makefile("rb")
            for line in f:
                if not line.strip():
                    continue
                try:
                    try:
                        msg = json.loads(line)
                    except ValueError as e:
                        raise ProtocolError("bad_request", f"not JSON: {e}")
                    if not isinstance(msg, dict) or not isinstance(msg.get("op"), str):
                        raise ProtocolError("bad_request", "expected an object with a string `op`")
                    out = self.handle(arm, msg)
                    out["ok"] = True
                except ProtocolError as e:
                    out = {"ok": False, "error": {"code": e.code, "message": e.message}}
                except Exception as e:  # a bug or an SDK exception: report, keep serving
                    log(f"error handling request: {e!r}")
                    out = {"ok": False, "error": {"code": "backend", "message": str(e)}}
                if isinstance(msg, dict) and "id" in msg:
                    out["id"] = msg["id"]
                self.reply(out)
                if out.get("ok") and msg.get("op") == "stop":
                    self.server.shutdown("stop requested")
                    break
        except OSError:
            pass
        finally:
            with arm.lock:
                if arm.controller == self.cid:
                    arm.controller = None
                    arm._damp("control connection closed")
            try:
                self.sock.close()
            except OSError:
                pass

    def handle(self, arm, msg):
        op = msg["op"]
        if self.role is None:
            if op != "hello":
                raise ProtocolError("bad_request", f"the first request must be `hello`, found `{op}`")
            proto = msg.get("protocol")
            if proto != PROTOCOL_VERSION:
                raise ProtocolError(
                    "protocol_mismatch",
                    f"protocol mismatch: client speaks {proto}, sidecar {SIDECAR_VERSION} speaks {PROTOCOL_VERSION}",
                )
            role = msg.get("role", "observer")
            if role not in ("control", "observer"):
                raise ProtocolError("bad_request", f"`role`: expected control or observer, found {role!r}")
            if role == "control":
                with arm.lock:
                    if arm.controller is not None:
                        raise ProtocolError("busy", "another client already controls this arm")
                    arm.controller = self.cid
            self.role = role
            out = arm.info()
            out["role"] = role
            return out
        if op == "hello":
            raise ProtocolError("bad_request", "hello was already sent on this connection")
        if op == "get_state":
            return arm.state()
        if op == "damping":
            # Any connection may stop the arm.
            arm.damping("damping requested")
            return arm.state()
        if op == "stop":
            arm.damping("stop requested")
            return arm.state()
        if op == "sim_fault":
            return arm.fault()
        if op in ("heartbeat", "joint_cmd", "eef_cmd", "gripper", "reset_to_home"):
            if self.role != "control":
                raise ProtocolError("not_controller", f"`{op}` needs the control connection (role = control)")
            if op == "heartbeat":
                return arm.heartbeat()
            if op == "joint_cmd":
                return arm.joint_cmd(msg)
            if op == "eef_cmd":
                return arm.eef_cmd(msg)
            if op == "gripper":
                return arm.gripper_cmd(msg)
            return arm.reset_to_home()
        raise ProtocolError(
            "bad_request",
            f"unknown op `{op}`; valid: hello, get_state, heartbeat, joint_cmd, eef_cmd, gripper, "
            "reset_to_home, damping, stop, sim_fault",
        )


class Server:
    def __init__(self, arm, host, port):
        self.arm = arm
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.sock.bind((host, port))
        self.sock.listen(8)
        self.sock.settimeout(0.05)
        self.stop_reason = None

    def shutdown(self, reason):
        if self.stop_reason is None:
            self.stop_reason = reason
        self.arm.stopping.set()

    def serve(self):
        while not self.arm.stopping.is_set():
            try:
                conn, _ = self.sock.accept()
            except socket.timeout:
                continue
            except OSError:
                break
            conn.settimeout(None)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            Connection(self, conn).start()


def parse_args(argv):
    p = argparse.ArgumentParser(description="VADF ARX5 sidecar (see module docstring)")
    p.add_argument("--backend", choices=["sim", "hardware"], required=True)
    p.add_argument("--model", default="X5", help="robot model known to the SDK (X5, L5, ...)")
    p.add_argument("--can", default="can0", help="CAN interface (hardware backend)")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=0, help="TCP port; 0 picks a free one")
    p.add_argument("--watchdog-ms", type=float, default=MAX_WATCHDOG_MS)
    p.add_argument("--max-joint-step", type=float, default=0.2, help="rad per command")
    p.add_argument("--max-gripper-step", type=float, default=0.02, help="m per command")
    p.add_argument("--max-eef-step-m", type=float, default=0.03)
    p.add_argument("--max-eef-step-rad", type=float, default=0.15)
    p.add_argument("--gain-scale", type=float, default=1.0, help="kp = default kp × this (hardware)")
    p.add_argument("--reset-timeout-s", type=float, default=15.0)
    p.add_argument("--sim-initial-joint-pos", type=float, nargs="+", default=None)
    p.add_argument("--sim-initial-gripper", type=float, default=0.0)
    p.add_argument("--exit-on-stdin-eof", action="store_true", help="exit (after damping) when stdin closes")
    a = p.parse_args(argv)
    if not (0 < a.watchdog_ms <= MAX_WATCHDOG_MS):
        p.error(f"--watchdog-ms must be in (0, {MAX_WATCHDOG_MS:.0f}], found {a.watchdog_ms}")
    for name in ("max_joint_step", "max_gripper_step", "max_eef_step_m", "max_eef_step_rad"):
        v = getattr(a, name)
        if not (math.isfinite(v) and v > 0):
            p.error(f"--{name.replace('_', '-')} must be positive, found {v}")
    if not (0 < a.gain_scale <= 1.0):
        p.error(f"--gain-scale must be in (0, 1], found {a.gain_scale}")
    return a


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        import arx5_interface as arx5
    except ImportError as e:
        log(f"cannot import arx5_interface ({e}); install it with `pip install arx5-interface==0.1.5`")
        return 2
    try:
        arm = Arm(args, arx5)
    except Exception as e:
        log(f"cannot start the {args.backend} backend: {e}")
        return 3
    server = Server(arm, args.host, args.port)

    def on_signal(signum, _frame):
        arm.damping(f"signal {signal.Signals(signum).name}")
        server.shutdown(f"signal {signal.Signals(signum).name}")

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)

    if args.exit_on_stdin_eof:

        def watch_stdin():
            try:
                while sys.stdin.buffer.read(4096):
                    pass
            except Exception:
                pass
            arm.damping("stdin closed (parent exited)")
            server.shutdown("stdin closed")

        threading.Thread(target=watch_stdin, daemon=True).start()

    threading.Thread(target=arm.watchdog_loop, daemon=True).start()
    port = server.sock.getsockname()[1]
    print(f"\n{READY_PREFIX} port={port} protocol={PROTOCOL_VERSION}", flush=True)
    log(f"{args.backend} backend, model {arm.kin.robot_config.robot_model}, listening on {args.host}:{port}")
    try:
        server.serve()
    finally:
        arm.damping(f"sidecar shutdown ({server.stop_reason})")
        try:
            arm.backend.close()
        except Exception as e:
            log(f"closing the backend: {e}")
        log(f"stopped: {server.stop_reason}; final mode {arm.mode}")
        print(f"VADF_ARX5_STOPPED mode={arm.mode}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
