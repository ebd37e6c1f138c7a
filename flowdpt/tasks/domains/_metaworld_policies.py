"""Faster scripted demonstrators for the Meta-World v3 classes whose shipped policies are too slow for 100 steps.

The shipped policies work in strict phases (rise, align in XY, descend, close slowly, lift, move), each starting once
the last has converged, at 1 cm/step: they first succeed at step 100-130. These overlap the phases (descend while
approaching, close hard once the fingers surround the object, carry it while lifting), and clip each action axis
separately (a far target: full speed on all three at once). They are **state-feedback** policies (the phase is
recomputed every step), so they recover from any state the noisy collection leaves them in; they read the true
goal in ``obs[-3:]``. The constructor defaults are the measured tuned constants (docs/domains/metaworld.md).

Observation (v3): ``obs[0:3]`` hand position, ``obs[3]`` gripper opening (1 open), ``obs[4:7]`` object position,
``obs[7:11]`` its quaternion, ``obs[11:18]`` a second object's, ``obs[18:36]`` all that one step earlier,
``obs[36:39]`` the goal."""
from __future__ import annotations

from typing import Callable

import numpy as np

from ..base import Demonstrator

Vec = np.ndarray
OPEN, CLOSE = -1.0, 1.0


def _act(hand: Vec, target: Vec, grip: float, gain: float = 25.0) -> np.ndarray:
    """P-control of the hand towards ``target``, each axis clipped to [-1, 1] (full speed on every axis)."""
    delta = np.clip(gain * (np.asarray(target, np.float64) - hand), -1.0, 1.0)
    return np.array([*delta, grip], np.float32)


def _lead(obs: np.ndarray, steps: float = 2.0) -> Vec:
    """Where the hand will be in about ``steps`` steps at its current velocity: the hand trails the commanded
    (mocap) position by a couple of steps, so steering the *predicted* position stops it on a target instead of
    overshooting by 1-2 cm."""
    return obs[0:3] + steps * (obs[0:3] - obs[18:21])


def _xy(a: Vec, b: Vec) -> float:
    return float(np.linalg.norm(a[:2] - b[:2]))


def _grasp_from_above(hand: Vec, aim: Vec, tol: float, clear: float, slope: float = 1.0) -> np.ndarray:
    """Descend onto ``aim`` while closing in on it in XY, fingers open; close them once they surround it. The hand
    stays ``clear + slope * xy-distance`` above ``aim`` (never higher than it already is), so it comes down
    diagonally instead of first aligning and then descending."""
    d = _xy(hand, aim)
    if d < tol and hand[2] < aim[2] + tol:                                   # fingers around it: close
        return _act(hand, aim, CLOSE)
    z = aim[2] if d < tol else max(aim[2], min(hand[2], aim[2] + clear + slope * d))
    return _act(hand, np.array([*aim[:2], z]), CLOSE if d < tol and hand[2] < aim[2] + 2 * tol else OPEN)


class PickOutOfHole(Demonstrator):
    """Grasp the puck in the hole, lift it and carry it to the goal. Faster: descends while approaching (staying
    above the rim of the hole), closes the gripper at full effort as soon as it is at grasp height, and moves
    straight to the goal once the puck has left the hole instead of first rising to the goal's height."""

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        hand, grip, puck, goal = obs[0:3], obs[3], obs[4:7], obs[36:39]
        grasp = puck + np.array([0.0, 0.0, 0.02])
        d = _xy(hand, puck)
        if puck[2] > 0.04 and d < 0.03 and grip < 0.7:  # puck in hand: lift out vertically, then to the goal
            if puck[2] < 0.08:
                return _act(hand, np.array([*puck[:2], 0.2]), CLOSE, 50)
            return _act(hand, goal + (hand - puck) * [0, 0, 1], CLOSE, 50)
        if d < 0.02 and hand[2] - grasp[2] < 0.015:     # fingers around the puck: hold still while closing
            return _act(hand, grasp, CLOSE, 50) if grip > 0.6 else _act(hand, [*puck[:2], 0.2], CLOSE, 50)
        # approach: above the puck, lower as the hand gets closer (the rim is around z = 0.1); start closing
        # the fingers on the way down so that they meet the puck as the hand arrives
        z = grasp[2] if d < 0.02 else max(grasp[2], min(hand[2], 0.08 + 0.8 * d))
        closing = d < 0.02 and hand[2] - grasp[2] < 0.05
        return _act(hand, np.array([*puck[:2], z]), CLOSE if closing else OPEN, 50)


class HandlePull(Demonstrator):
    """Grasp the handle's grip and pull it straight up. Faster: the shipped policy pushes the grip from in front with
    the closed gripper, slips off every few steps and has a bug in its descend phase (it returns a scalar target, the
    grip's height on all three axes), so the handle (a damped slide joint) creeps up over 100+ steps. Here the open
    fingers drop around the grip (a cylinder along x; the fingers close along y), close, and lift it at full speed."""

    def __init__(self, dz: float = 0.0, closed: float = 0.8, lift: float = 0.3):
        self.dz, self.closed, self.lift = dz, closed, lift

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        hand, grip, handle, goal = obs[0:3], obs[3], obs[4:7], obs[36:39]
        grasp = handle + np.array([0.0, 0.0, self.dz])
        d = _xy(hand, grasp)
        if d < 0.03 and grip < self.closed and hand[2] < grasp[2] + 0.04:   # holding: lift at the handle's pace
            a = _act(hand, np.array([*grasp[:2], goal[2] + 0.1]), CLOSE)
            a[2] = min(a[2], self.lift)
            return a
        if d < 0.02 and hand[2] < grasp[2] + 0.015:     # fingers around the grip: close
            return _act(hand, grasp, CLOSE)
        # approach: keep the fingertips above the grip until aligned over it
        z = grasp[2] if d < 0.02 else max(grasp[2], min(hand[2], grasp[2] + 0.06 + d))
        return _act(hand, np.array([*grasp[:2], z]), OPEN)


class BinPicking(Demonstrator):
    """Pick the cube from the red bin, carry it over the walls and lower it into the blue bin. Faster: closes at full
    effort as soon as the fingers are around the cube (the shipped policy waits for a height error the fingers never
    reach, because the hand cannot go below z = 0.07 here: ~40 steps), lifts only as high as the walls need and heads
    for the goal bin's floor as soon as the cube is past them."""

    BIN = np.array([0.12, 0.7])

    def __init__(self, closed: float = 0.8, margin: float = 0.07, tol: float = 0.008, gain: float = 40.0):
        self.closed, self.margin, self.tol, self.gain = closed, margin, tol, gain

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        hand, grip, cube = _lead(obs), obs[3], obs[4:7]
        # grasp point, kept far enough from the bin walls (inner faces x = -0.215, -0.025; y = 0.605, 0.795) for
        # the open fingers (outer faces 5 cm from the hand in y, 1.5 cm in x) to go down inside the bin; a cube
        # near a wall is then grasped off-centre and dragged off the wall by the closing fingers
        aim = np.array([np.clip(cube[0], -0.19, -0.05), np.clip(cube[1], 0.6 + self.margin, 0.8 - self.margin),
                        max(cube[2] + 0.03, 0.075)])  # (the hand cannot go below z = 0.07 in this env)
        err = np.abs(hand[:2] - aim[:2]).max()
        held = grip < self.closed and _xy(hand, cube) < 0.03 and -0.01 < hand[2] - cube[2] < 0.07
        if held and cube[2] > 0.035:
            # carry towards the bin centre; over the walls between the bins (x in [-0.03, 0.03]) the cube's
            # bottom must stay above them (z > 0.06, so its centre above 0.085)
            if cube[0] < 0.06:
                want = np.array([*(self.BIN if cube[2] > 0.085 else cube[:2]), 0.105])
            else:
                want = np.array([*self.BIN, 0.03])
            return _act(hand, want + (hand - cube), CLOSE, self.gain)
        if err < self.tol + 0.004 and hand[2] < aim[2] + 0.015:           # fingers around the cube: close
            lift = 0.1 if grip < self.closed else 0.0
            return _act(hand, aim + [0.0, 0.0, lift], CLOSE, self.gain)
        # approach: fingertips above the walls (6 cm) until aligned, then straight down; start closing just
        # before arriving
        z = aim[2] if err < self.tol else max(aim[2], 0.125)
        closing = err < self.tol + 0.004 and hand[2] < aim[2] + 0.02 and grip > 0.35  # (< 0.35: closed, empty)
        return _act(hand, np.array([*aim[:2], z]), CLOSE if closing else OPEN, self.gain)


class DoorLock(Demonstrator):
    """Push the lock lever on the door down through a quarter turn. Faster: the shipped policy rises 30 cm above the
    lock before it descends, and its pressing phase ends as soon as the hand has slid 2 cm along the lever, so it
    often stops short and re-approaches from the top. Here the hand goes straight to just above the lever's tip and
    keeps pushing it down along its arc while it is in contact."""

    def __init__(self, dx: float = -0.02, dy: float = -0.02, dz: float = 0.04, push: float = 0.12, grip: float = OPEN):
        self.off = np.array([dx, dy, dz])
        self.push, self.grip = push, grip

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        hand, tip, goal = _lead(obs), obs[4:7], obs[36:39]
        above = tip + self.off       # fingertips (4.5 cm below the hand) just above the lever's tip
        near = _xy(hand, above) < 0.02
        pressing = (abs(hand[1] - above[1]) < 0.02 and -0.01 < hand[0] - tip[0] < 0.05
                    and hand[2] < tip[2] + self.off[2] + 0.02)
        if near and hand[2] < above[2] + 0.02 or pressing and tip[2] < goal[2] + 0.09:
            # push the tip down and towards the hinge (-x) along its arc, past the goal height
            return _act(hand, np.array([tip[0] - self.push, above[1], goal[2] - 0.05]), self.grip)
        # approach with the fingertips 2 cm above the lever until over the tip; while they are lower than
        # that, keep the open fingers (5 cm behind the hand in y) in front of the lever
        z = above[2] if near else max(above[2] + 0.02, min(hand[2], above[2] + 0.02 + _xy(hand, above)))
        y = above[1] if hand[2] > tip[2] + 0.055 else min(above[1], tip[1] - 0.06)
        return _act(hand, np.array([above[0], y, z]), self.grip)


class PegUnplugSide(Demonstrator):
    """Grasp the peg sticking out of the side of the box and pull it out along +x. Faster: the shipped policy rises
    20 cm above the peg first, grips with effort 0.1 (the peg slips) and pulls at a quarter of full speed; here the
    hand drops straight onto the peg, grips at full effort and pulls at full speed towards the goal."""

    def __init__(self, dx: float = -0.02, z: float = 0.15, closed: float = 0.9, clear: float = 0.07):
        self.dx, self.z, self.closed, self.clear = dx, z, closed, clear

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        hand, grip, peg, goal = _lead(obs), obs[3], obs[4:7], obs[36:39]
        aim = np.array([peg[0] + self.dx, peg[1], self.z + (peg[2] - 0.13)])
        d = _xy(hand, aim)
        if grip < self.closed and np.abs(obs[0:3] - aim).max() < 0.04:     # holding: pull past the goal
            return _act(hand, goal + (aim - peg) + [0.05, 0.0, 0.0], CLOSE)
        if d < 0.02 and hand[2] < aim[2] + 0.015:                         # fingers around the peg: close
            return _act(hand, aim, CLOSE)
        # approach with the (open, 10 cm wide) fingertips clear above the peg, then drop onto it
        z = aim[2] if d < 0.02 else aim[2] + self.clear
        return _act(hand, np.array([*aim[:2], z]), CLOSE if d < 0.02 and hand[2] < aim[2] + 0.03 else OPEN)


class Basketball(Demonstrator):
    """Grasp the ball, lift it over the hoop and drop it in. Faster: the shipped policy rises 30 cm above the ball
    before it descends, and lifts the ball vertically to the hoop's height before moving towards it; here the hand
    descends while approaching and moves towards the hoop while lifting (staying 10 cm in front of the rim until the
    ball is above it)."""

    def __init__(self, dz: float = 0.01, closed: float = 0.75, back: float = 0.1, rim: float = 0.25):
        self.dz, self.closed, self.back, self.rim = dz, closed, back, rim

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        hand, grip, ball, goal = _lead(obs), obs[3], obs[4:7], obs[36:39]
        aim = ball + np.array([0.0, 0.0, self.dz])
        if grip < self.closed and _xy(obs[0:3], ball) < 0.03 and obs[2] - ball[2] < 0.05:   # holding
            above = ball[2] > self.rim
            want = np.array([goal[0], goal[1] - (0.0 if above else self.back), 0.32])
            return _act(hand, want + (hand - ball), CLOSE)
        return _grasp_from_above(hand, aim, tol=0.02, clear=0.05)


class Disassemble(Demonstrator):
    """Grasp the wrench's handle and lift the wrench off its peg. Faster: the shipped policy aims the hand lower than
    it can go (the fingertips reach the table first), so it alternates between "descend" and "lift" and the grip
    (effort 0.8) slips; here the hand grasps at the height it can reach, grips at full effort and lifts straight up
    at full speed until the wrench is off."""

    def __init__(self, dx: float = -0.02, z: float = 0.055, closed: float = 0.8, lift: float = 1.0):
        self.dx, self.z, self.closed, self.lift = dx, z, closed, lift

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        hand, grip, wrench, goal = _lead(obs), obs[3], obs[4:7], obs[36:39]
        aim = np.array([wrench[0] + self.dx, wrench[1], max(self.z, wrench[2] + 0.03)])
        if grip < self.closed and _xy(obs[0:3], aim) < 0.03 and obs[2] - wrench[2] < 0.075:  # holding: lift
            a = _act(hand, np.array([*hand[:2], goal[2] + 0.15]), CLOSE)
            a[2] = min(a[2], self.lift)
            return a
        return _grasp_from_above(hand, aim, tol=0.015, clear=0.02, slope=0.8)


class BoxClose(Demonstrator):
    """Grasp the lid by its handle, carry it over the box and put it on. Faster: the shipped policy closes its
    gripper before it is over the handle and then pushes down on it with closed fingers, creeping down at ~3 mm/step
    for ~40 steps; here the open fingers drop around the handle at full speed, close, and the hand carries the lid
    straight towards the goal while lifting."""

    def __init__(self, dz: float = 0.06, closed: float = 0.5, carry: float = 0.03, clear: float = 0.06):
        self.dz, self.closed, self.carry, self.clear = dz, closed, carry, clear

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        hand, grip, lid, goal = _lead(obs), obs[3], obs[4:7], obs[36:39]
        aim = lid + np.array([0.0, 0.0, self.dz])
        if grip < self.closed and _xy(obs[0:3], lid) < 0.03 and obs[2] - lid[2] < self.dz + 0.02:  # holding
            if lid[2] < 0.045:                                                # lift it clear first
                return _act(hand, np.array([*aim[:2], aim[2] + 0.1]), CLOSE)
            want = goal + [0.0, 0.0, self.carry if _xy(lid, goal) > 0.04 else -0.05]
            return _act(hand, want + (hand - lid), CLOSE)
        # approach with the fingertips clear of the handle (the lid may still be settling), then drop
        return _grasp_from_above(hand, aim, tol=0.015, clear=self.clear)


POLICIES: dict[str, Callable[[], Demonstrator]] = {
    "pick-out-of-hole-v3": PickOutOfHole,
    "handle-pull-v3": HandlePull,
    "bin-picking-v3": BinPicking,
    "door-lock-v3": DoorLock,
    "peg-unplug-side-v3": PegUnplugSide,
    "basketball-v3": Basketball,
    "disassemble-v3": Disassemble,
    "box-close-v3": BoxClose,
}
