#!/usr/bin/env python3
"""VADF ARX5 sidecar: owns the arm's controller and serves it over loopback TCP.

Protocol (version PROTOCOL_VERSION): one JSON object per line in each
direction, request then reply. The first request on a connection must be
`hello` with the client's protocol version, the session token and a role
(`control`: the one connection that may command the arm and `stop` the
sidecar; `observer`: read-only, any number). The token is a per-start secret
the sidecar reads from the first line of its stdin at launch (never argv or
env); a hello without it is refused and the connection closed.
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

Exclusive: the sidecar holds an exclusive lock (flock) on
<--lock-dir>/vadf-arx5-<can>.lock for its whole life (the kernel drops it when
the process dies, however it dies), so two sidecars never command one arm: the
second exits naming the holder's pid. The sim backend takes the same lock (it
stands for the arm on that interface). It serves loopback only, unless
--allow-remote.

Safety, independent of the client: non-finite values are refused; targets are
clipped to the joint position and gripper limits and capped per command
(--max-joint-step, --max-gripper-step, --max-eef-step-m/-rad); the SDK (or the
simulation) additionally limits joint and gripper velocity. A watchdog puts
the arm into damping when the controlling client is silent for --watchdog-ms
(at most 200 ms); damping also follows the control connection closing,
SIGINT/SIGTERM, stdin closing (--exit-on-stdin-eof) and `stop`. The watchdog
cannot die silently: an exception in it damps the arm and enters the emergency
state, and `get_state` reports its heartbeat (`watchdog_age_ms`) so a client
sees a stalled one. Homing runs under --reset-timeout-s, enforced by the
watchdog too. An SDK emergency (repeated over-current, bad readings) is
reported as mode `emergency`; commands are then refused until the sidecar is
restarted.

The sidecar prints exactly one line `VADF_ARX5_READY port=<port>` on stdout
once it listens; everything else it prints is log output.
"""

import argparse
import fcntl
import hmac
import ipaddress
import json
import math
import os
import re
import signal
import socket
import sys
import threading
import time

import numpy as np

PROTOCOL_VERSION = 2
SIDECAR_VERSION = "0.2.0"
MAX_WATCHDOG_MS = 200.0
READY_PREFIX = "VADF_ARX5_READY"
TOKEN_MIN_LEN = 32
# Linux interface names: at most 15 characters (IFNAMSIZ), no `/`.
IFACE_RE = re.compile(r"^[A-Za-z0-9_.-]{1,15}$")
LOG_FILE = None


def emit(stream, line):
    """Writes one line; a closed pipe (the client died) is not an error here."""
    try:
        print(line, file=stream, flush=True)
    except (OSError, ValueError):
        pass


def log(msg):
    """Logs to stderr and, with --log-file, to that file with a wall-clock time."""
    emit(sys.stderr, f"[arx5-sidecar] {msg}")
    if LOG_FILE is not None:
        emit(LOG_FILE, f"t={time.time():.6f} pid={os.getpid()} {msg}")


class StartupError(Exception):
    """A reason not to start, for the log and the exit status."""


class InterfaceLock:
    """An exclusive flock on <lock_dir>/vadf-arx5-<iface>.lock, held for the
    process's life; the file holds the holder's pid."""

    def __init__(self, lock_dir, iface):
        if not IFACE_RE.match(iface):
            raise StartupError(f"--can `{iface}`: not an interface name (letters, digits, `_.-`, at most 15)")
        os.makedirs(lock_dir, exist_ok=True)
        self.path = os.path.join(lock_dir, f"vadf-arx5-{iface}.lock")
        try:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise StartupError(f"cannot open the interface lock {self.path}: {e}; use --lock-dir")
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            holder = self._holder(fd)
            os.close(fd)
            raise StartupError(
                f"CAN interface `{iface}` is already in use by another sidecar (pid {holder}, lock {self.path}): "
                "two controllers must never command one arm; stop that one first"
            )
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        self.fd = fd

    @staticmethod
    def _holder(fd):
        # The holder writes its pid right after locking: wait a moment for it.
        for _ in range(20):
            text = os.pread(fd, 32, 0).decode("ascii", "replace").strip()
            if text:
                return text
            time.sleep(0.01)
        return "unknown"


def read_token():
    """The session token: the first line of stdin, written by the client at launch."""
    line = sys.stdin.buffer.readline().strip().decode("ascii", "replace")
    if len(line) < TOKEN_MIN_LEN:
        raise StartupError(
            f"expected the session token (at least {TOKEN_MIN_LEN} characters) on the first line of stdin, "
            f"found {len(line)} characters; the Rust client writes it when it starts the sidecar"
        )
    return line


def is_loopback(host):
    """Whether every address `host` resolves to is a loopback address."""
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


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
        self.hang_homing = False  # sim_fault homing_hang: the next homing never returns
        # Homing runs outside the Arm lock; every state change goes through this one.
        self._lock = threading.RLock()

    def _now_tick(self):
        return int((time.monotonic() - self.t0) / self.kin.dt)

    def _advance(self):
        with self._lock:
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
        with self._lock:
            self._advance()
            torque = self.kin.gravity_torque(self.pos) if self.kp_on else np.zeros(self.kin.dof)
            return self.pos.copy(), self.vel.copy(), torque, self.gripper, self.gripper_vel

    def set_target(self, pos, gripper):
        with self._lock:
            self._advance()
            self.target = np.array(pos, dtype=np.float64)
            self.gripper_target = float(gripper)

    def enable(self, gain_scale):
        with self._lock:
            self._advance()
            self.target = self.pos.copy()
            self.gripper_target = self.gripper
            self.kp_on = True

    def reset_to_home(self, gain_scale, timeout_s):
        """Drives to the home pose at the velocity limits and waits until there."""
        if self.hang_homing:
            log("sim: homing hangs (sim_fault homing_hang)")
            threading.Event().wait()
        self.enable(gain_scale)
        self.set_target(self.kin.home_joint_pos, 0.0)
        deadline = time.monotonic() + timeout_s
        while True:
            pos, _, _, g, _ = self.joint_state()
            if np.max(np.abs(pos - self.kin.home_joint_pos)) < 1e-9 and abs(g) < 1e-9:
                return
            if not self.kp_on:
                raise ProtocolError("damping", "damping requested during reset_to_home")
            if time.monotonic() > deadline:
                raise ProtocolError("backend", f"reset_to_home did not reach home within {timeout_s} s")
            time.sleep(0.005)

    def set_damping(self):
        with self._lock:
            self._advance()
            self.kp_on = False
            self.vel[:] = 0.0
            self.target = self.pos.copy()

    def in_emergency(self):
        return self.emergency

    def fault(self):
        """Simulates the SDK's emergency state: damping, forever."""
        with self._lock:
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
        self.damp_pending = None
        self.target = None
        self.gripper_target = 0.0
        self.last_cmd = time.monotonic()
        self.watchdog_s = args.watchdog_ms / 1000.0
        self.watchdog_fired = 0
        self.last_watchdog_silence_ms = None
        self.clip_count = 0
        self.controller = None  # id of the control connection
        self.stopping = threading.Event()
        self.busy_deadline = math.inf  # homing must end by then (monotonic s)
        self.homing = None  # the thread running the backend's homing
        self.watchdog_beat = time.monotonic()  # end of the watchdog's last check
        self.watchdog_fault = None  # sim_fault: "watchdog_raise" or "watchdog_hang"
        self.interface_lock = None  # held for the process's life (set by start)

    # -- state ---------------------------------------------------------------
    def info(self):
        return {
            "protocol": PROTOCOL_VERSION,
            "sidecar": SIDECAR_VERSION,
            "sdk": "arx5-interface " + sdk_version(),
            "backend": self.backend.name,
            "robot_model": self.kin.robot_config.robot_model,
            "can_interface": self.args.can,
            "joint_dof": self.kin.dof,
            "controller_dt": self.kin.dt,
            "watchdog_ms": self.args.watchdog_ms,
            "max_joint_step": self.args.max_joint_step,
            "max_gripper_step": self.args.max_gripper_step,
            "max_eef_step_m": self.args.max_eef_step_m,
            "max_eef_step_rad": self.args.max_eef_step_rad,
            "max_tracking_error": self.args.max_tracking_error,
            "gain_scale": self.args.gain_scale,
            "home_joint_pos": self.kin.home_joint_pos.tolist(),
            "home_pose": self.kin.home_pose.tolist(),
            "limits": self.kin.limits(),
        }

    def _check_emergency(self):
        if self.mode != "emergency" and self.backend.in_emergency():
            self._enter_emergency("sdk emergency state (over-current or bad joint readings); restart the sidecar")

    def _enter_emergency(self, reason):
        """Damping, then the sticky emergency state: commands refused until restart."""
        try:
            self.backend.set_damping()
        except Exception as e:
            log(f"set_to_damping failed: {e}")
        self.mode = "emergency"
        self.reason = reason
        self.target = None
        log("EMERGENCY: " + reason)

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
                "watchdog_age_ms": self.watchdog_age_ms(),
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
        # A blocked or lagging arm must not wind its target up.
        measured = self.backend.joint_state()[0]
        near, far = cap_step(capped, measured, self.args.max_tracking_error)
        if far:
            flags.append("tracking_error")
            capped = np.clip(near, k.pos_min, k.pos_max)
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
            return {"mode": self.mode, "watchdog_age_ms": self.watchdog_age_ms()}

    def watchdog_age_ms(self):
        """Time since the watchdog last finished a check, ms."""
        return (time.monotonic() - self.watchdog_beat) * 1000.0

    def reset_to_home(self):
        """Homes in a worker thread under --reset-timeout-s; damping on overrun."""
        timeout = self.args.reset_timeout_s
        with self.lock:
            self._check_emergency()
            if self.mode == "emergency":
                raise ProtocolError("emergency", f"cannot reset: {self.reason}")
            if self.homing is not None and self.homing.is_alive():
                raise ProtocolError(
                    "busy", "the previous reset_to_home overran its deadline and still runs in the SDK; restart the sidecar"
                )
            self.busy = True
            self.busy_deadline = time.monotonic() + timeout
            self.damp_pending = None
            outcome = {}
            homing = threading.Thread(target=self._home, args=(timeout, outcome), daemon=True)
            self.homing = homing
            homing.start()
        # The watchdog damps at the deadline; the reply waits a little longer.
        homing.join(timeout + 1.0)
        with self.lock:
            self.busy = False
            self.busy_deadline = math.inf
            return self._finish_homing(homing.is_alive(), outcome.get("error"), timeout)

    def _home(self, timeout, outcome):
        try:
            self.backend.reset_to_home(self.args.gain_scale, timeout)
        except BaseException as e:
            outcome["error"] = e

    def _finish_homing(self, hung, error, timeout):
        """The reply to reset_to_home (under the lock): state, or an error after damping."""
        if hung and self.damp_pending is None:
            self.damp_pending = f"reset_to_home did not return within {timeout} s"
        self._check_emergency()
        if self.mode == "emergency":
            raise ProtocolError("emergency", f"the arm entered the emergency state while homing: {self.reason}")
        if self.damp_pending is not None:
            # Damping was asked for (signal, watchdog, observer, deadline)
            # while the SDK was homing: honour it now.
            reason, self.damp_pending = self.damp_pending, None
            self._damp(reason)
            raise ProtocolError("damping", f"damping requested during reset_to_home ({reason})")
        if isinstance(error, ProtocolError):
            self._damp(f"reset failed: {error.message}")
            raise error
        if error is not None:
            self._damp("reset failed")
            raise ProtocolError("backend", f"reset_to_home failed: {error}")
        # The SDK's reset ends commanding home (gripper closed); keep that
        # target rather than the measured pose of the last few mm of travel.
        self.target = self.kin.home_joint_pos.copy()
        self.gripper_target = 0.0
        self.mode = "position"
        self.reason = "reset_to_home"
        self.last_cmd = time.monotonic()
        return self.state()

    def _damp(self, reason):
        if self.mode == "emergency":
            return
        if self.busy:
            self.damp_pending = reason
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

    def fault(self, msg):
        """sim_fault: `what` = emergency (default), watchdog_raise, watchdog_hang, homing_hang."""
        what = msg.get("what", "emergency")
        if self.backend.name != "sim":
            raise ProtocolError("bad_request", "sim_fault is only available on the sim backend")
        with self.lock:
            if what == "emergency":
                self.backend.fault()
                self._check_emergency()
            elif what in ("watchdog_raise", "watchdog_hang"):
                self.watchdog_fault = what
            elif what == "homing_hang":
                self.backend.hang_homing = True
            else:
                raise ProtocolError(
                    "bad_request", f"`what`: {what!r}; valid: emergency, watchdog_raise, watchdog_hang, homing_hang"
                )
            return {"mode": self.mode}

    def watchdog_loop(self):
        """Damps a silent controller and overrunning homing. Never dies
        silently: any exception damps the arm and enters the emergency state."""
        period = min(0.005, self.watchdog_s / 10.0)
        try:
            while not self.stopping.is_set():
                time.sleep(period)
                self._watchdog_check()
                self.watchdog_beat = time.monotonic()
        except BaseException as e:
            self._watchdog_failed(e)

    def _watchdog_check(self):
        if self.watchdog_fault == "watchdog_raise":
            raise RuntimeError("injected watchdog fault (sim_fault watchdog_raise)")
        if self.watchdog_fault == "watchdog_hang":
            log("sim: the watchdog hangs (sim_fault watchdog_hang)")
            threading.Event().wait()
        with self.lock:
            self._check_emergency()
            now = time.monotonic()
            if self.busy:
                if now > self.busy_deadline:
                    self.busy_deadline = math.inf
                    self._damp(f"reset_to_home overran its deadline of {self.args.reset_timeout_s} s")
                return
            if self.mode == "position":
                silence = now - self.last_cmd
                if silence > self.watchdog_s:
                    self.watchdog_fired += 1
                    self.last_watchdog_silence_ms = silence * 1000.0
                    self._damp(f"watchdog: no command for {silence * 1000.0:.0f} ms (limit {self.args.watchdog_ms:.0f} ms)")

    def _watchdog_failed(self, e):
        reason = f"watchdog failed ({e!r}); restart the sidecar"
        got = self.lock.acquire(timeout=1.0)
        try:
            self._enter_emergency(reason)
        except BaseException as e2:
            log(f"entering the emergency state after a watchdog failure failed too: {e2!r}")
        finally:
            if got:
                self.lock.release()


class Connection(threading.Thread):
    counter = 0

    def __init__(self, server, sock):
        super().__init__(daemon=True)
        Connection.counter += 1
        self.cid = Connection.counter
        self.server = server
        self.sock = sock
        self.role = None
        self.refused = False  # a failed hello: the connection is closed after the reply

    def reply(self, obj):
        try:
            line = json.dumps(obj, allow_nan=False)
        except ValueError as e:
            # Never send NaN or infinity (the SDK read a bad value): an error instead.
            err = {"code": "not_finite", "message": f"the reply would hold NaN or infinity ({e})"}
            line = json.dumps({"ok": False, "id": obj.get("id"), "error": err})
        self.sock.sendall((line + "\n").encode())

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
                if self.refused:
                    break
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

    def hello(self, arm, msg):
        """Version, then token, then role; a bad token closes the connection."""
        proto = msg.get("protocol")
        if proto != PROTOCOL_VERSION:
            self.refused = True
            raise ProtocolError(
                "protocol_mismatch",
                f"protocol mismatch: client speaks {proto}, sidecar {SIDECAR_VERSION} speaks {PROTOCOL_VERSION}",
            )
        token = msg.get("token")
        if not isinstance(token, str) or not hmac.compare_digest(token.encode(), self.server.token.encode()):
            self.refused = True
            log(f"connection {self.cid}: hello with a bad or missing token refused")
            raise ProtocolError(
                "unauthorized",
                "bad or missing `token`: this sidecar accepts the client that started it "
                "(the token it read on stdin at launch)",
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

    def handle(self, arm, msg):
        op = msg["op"]
        if self.role is None:
            if op != "hello":
                raise ProtocolError("bad_request", f"the first request must be `hello`, found `{op}`")
            return self.hello(arm, msg)
        if op == "hello":
            raise ProtocolError("bad_request", "hello was already sent on this connection")
        if op == "get_state":
            return arm.state()
        if op == "damping":
            # Any connection may stop the arm.
            why = msg.get("reason")
            arm.damping(f"damping requested: {why[:200]}" if isinstance(why, str) else "damping requested")
            return arm.state()
        if op == "sim_fault":
            return arm.fault(msg)
        if op in ("heartbeat", "joint_cmd", "eef_cmd", "gripper", "reset_to_home", "stop"):
            if self.role != "control":
                raise ProtocolError("not_controller", f"`{op}` needs the control connection (role = control)")
            if op == "stop":
                arm.damping("stop requested")
                return arm.state()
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
    """Accepts connections; peers off this host only with --allow-remote."""

    def __init__(self, arm, host, port, token, allow_remote):
        self.arm = arm
        self.token = token
        self.allow_remote = allow_remote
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
            peer = conn.getpeername()[0]
            if not self.allow_remote and not ipaddress.ip_address(peer).is_loopback:
                log(f"refused a connection from {peer}: not loopback (start with --allow-remote to accept it)")
                conn.close()
                continue
            conn.settimeout(None)
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            Connection(self, conn).start()


def parse_args(argv):
    p = argparse.ArgumentParser(description="VADF ARX5 sidecar (see module docstring)")
    p.add_argument("--backend", choices=["sim", "hardware"], required=True)
    p.add_argument("--model", default="X5", help="robot model known to the SDK (X5, L5, ...)")
    p.add_argument("--can", default="can0", help="CAN interface (hardware backend)")
    p.add_argument("--host", default="127.0.0.1", help="listen address; loopback unless --allow-remote")
    p.add_argument(
        "--allow-remote",
        action="store_true",
        help="accept a non-loopback --host and remote peers (the protocol is not encrypted: trusted networks only)",
    )
    p.add_argument("--lock-dir", default="/tmp", help="where the per-interface lock files live (one for the machine)")
    p.add_argument("--log-file", default=None, help="also append the log here, with wall-clock times")
    p.add_argument("--port", type=int, default=0, help="TCP port; 0 picks a free one")
    p.add_argument("--watchdog-ms", type=float, default=MAX_WATCHDOG_MS)
    p.add_argument("--max-joint-step", type=float, default=0.2, help="rad per command")
    p.add_argument("--max-gripper-step", type=float, default=0.02, help="m per command")
    p.add_argument("--max-eef-step-m", type=float, default=0.03)
    p.add_argument("--max-eef-step-rad", type=float, default=0.15)
    p.add_argument("--max-tracking-error", type=float, default=0.5, help="rad between target and measured position")
    p.add_argument("--gain-scale", type=float, default=1.0, help="kp = default kp × this (hardware)")
    p.add_argument("--reset-timeout-s", type=float, default=15.0)
    p.add_argument("--sim-initial-joint-pos", type=float, nargs="+", default=None)
    p.add_argument("--sim-initial-gripper", type=float, default=0.0)
    p.add_argument("--exit-on-stdin-eof", action="store_true", help="exit (after damping) when stdin closes")
    a = p.parse_args(argv)
    if not (0 < a.watchdog_ms <= MAX_WATCHDOG_MS):
        p.error(f"--watchdog-ms must be in (0, {MAX_WATCHDOG_MS:.0f}], found {a.watchdog_ms}")
    for name in ("max_joint_step", "max_gripper_step", "max_eef_step_m", "max_eef_step_rad", "max_tracking_error"):
        v = getattr(a, name)
        if not (math.isfinite(v) and v > 0):
            p.error(f"--{name.replace('_', '-')} must be positive, found {v}")
    if not (0 < a.gain_scale <= 1.0):
        p.error(f"--gain-scale must be in (0, 1], found {a.gain_scale}")
    return a


def start(args):
    """Token, interface lock, SDK, backend and listening socket; StartupError otherwise."""
    global LOG_FILE
    if args.log_file is not None:
        LOG_FILE = open(args.log_file, "a", buffering=1)
    if not args.allow_remote and not is_loopback(args.host):
        raise StartupError(f"--host {args.host} is not a loopback address; add --allow-remote to serve it (trusted networks only)")
    token = read_token()
    lock = InterfaceLock(args.lock_dir, args.can)
    try:
        import arx5_interface as arx5
    except ImportError as e:
        raise StartupError(f"cannot import arx5_interface ({e}); install it with `pip install arx5-interface==0.1.5`")
    try:
        arm = Arm(args, arx5)
    except Exception as e:
        raise StartupError(f"cannot start the {args.backend} backend: {e}")
    arm.interface_lock = lock
    try:
        server = Server(arm, args.host, args.port, token, args.allow_remote)
    except OSError as e:
        arm.backend.close()
        raise StartupError(f"cannot listen on {args.host}:{args.port}: {e}")
    return arm, server


def main(argv=None):
    args = parse_args(sys.argv[1:] if argv is None else argv)
    try:
        arm, server = start(args)
    except StartupError as e:
        log(str(e))
        return 3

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
            try:
                arm.damping("stdin closed (parent exited)")
            finally:
                server.shutdown("stdin closed")

        threading.Thread(target=watch_stdin, daemon=True).start()

    threading.Thread(target=arm.watchdog_loop, daemon=True).start()
    port = server.sock.getsockname()[1]
    emit(sys.stdout, f"\n{READY_PREFIX} port={port} protocol={PROTOCOL_VERSION}")
    log(f"{args.backend} backend, model {arm.kin.robot_config.robot_model}, {args.can}, listening on {args.host}:{port}")
    try:
        server.serve()
    finally:
        arm.damping(f"sidecar shutdown ({server.stop_reason})")
        try:
            arm.backend.close()
        except Exception as e:
            log(f"closing the backend: {e}")
        log(f"stopped: {server.stop_reason}; final mode {arm.mode}")
        emit(sys.stdout, f"VADF_ARX5_STOPPED mode={arm.mode}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
