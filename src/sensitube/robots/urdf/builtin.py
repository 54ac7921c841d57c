"""The arms known by name (:data:`BUILT_IN_ARMS`): the UR5 and the Franka Panda of
example-robot-data, each with its worked case, uncertainty preset, gains and friction,
and where their numbers come from."""

from __future__ import annotations

from dataclasses import dataclass

from .model import DEFAULT_GAINS, ComputedTorqueGains

#: The UR5's rest-to-rest case of docs/robots.md (rad): shoulder lift and elbow folded,
#: wrist down; 1.2 rad on the base joint in 3 s.
UR5_CASES = ({"start": [0.0, -1.2, 1.2, -1.57, -1.57, 0.0],
              "goal": [1.2, -0.6, 0.8, -1.2, -1.57, 0.5]},)
#: The UR5's calibration moves of the residual study (rad): other joints, directions and
#: amplitudes than the test move :data:`UR5_CASES`, at similar joint speeds.
UR5_CALIBRATION = (
    {"start": [0.0, -1.2, 1.2, -1.57, -1.57, 0.0], "goal": [-1.0, -1.6, 1.6, -1.0, -1.2, -0.6]},
    {"start": [0.5, -1.0, 1.0, -1.57, -1.57, 0.0], "goal": [1.5, -1.4, 0.6, -2.0, -1.9, 0.8]},
    {"start": [-0.5, -1.5, 1.4, -1.2, -1.57, 0.5], "goal": [0.4, -0.9, 1.1, -1.7, -1.3, -0.5]},
)
#: The bounds of :meth:`URDFRobot.default_uncertainty`, by keyword of
#: :meth:`URDFRobot.uncertainty` (kg, m, fraction, fraction, rad).
UNCERTAINTY_PRESET = {"payload_mass": 0.5, "payload_com": 0.02, "friction": 0.5,
                      "link_mass": 0.05, "initial_joint": 0.002}
@dataclass(frozen=True)
class BuiltInArm:
    """An arm :func:`sensitube.robots.get_robot` knows by name: its example-robot-data
    ``file`` and ``tip`` link, its worked ``cases``, its uncertainty ``preset`` (keywords
    of :meth:`URDFRobot.uncertainty`), its ``gains``, the nominal joint friction
    ``damping`` (``None``: the URDF's, or ``friction_per_effort``'s), the nominal
    ``payload_mass`` (kg) and the residual study's ``calibration`` moves (``None``: those
    of :meth:`URDFArm.residual_defaults` for an arm without its own)."""

    file: str
    tip: str
    cases: tuple
    preset: dict
    gains: ComputedTorqueGains = DEFAULT_GAINS
    damping: tuple | None = None
    payload_mass: float = 1.0
    calibration: tuple | None = None


#: The Panda's rest-to-rest case (rad): from Franka's "ready" pose (franka_ros,
#: MoveIt's ``ready`` state: 0, -pi/4, 0, -3 pi/4, 0, pi/2, pi/4) to a pose 0.4-0.8 rad
#: away on every joint, inside the joint limits.
PANDA_CASES = ({"start": [0.0, -0.7854, 0.0, -2.3562, 0.0, 1.5708, 0.7854],
                "goal": [0.8, -0.3, 0.4, -2.0, 0.4, 2.0, 1.2]},)
#: The Panda's nominal viscous joint friction (N m s/rad): the slope at rest of the
#: friction identified by Gaz, Cognetti, Oliva, Robuffo Giordano and De Luca, "Dynamic
#: identification of the Franka Emika Panda robot with retrieval of feasible parameters
#: using penalty-based optimization", IEEE RA-L 4(4), 2019 (their model
#: phi1 / (1 + exp(-phi2 (v + phi3))), slope phi1 phi2 e / (1 + e)^2, e = exp(-phi2
#: phi3), with phi from their code, github.com/marcocognetti/FrankaEmikaPandaDynModel).
#: The URDF's damping (0.003) is a simulator's placeholder.
PANDA_DAMPING = (0.69, 1.95, 1.54, 1.77, 1.73, 1.26, 1.46)
#: The Panda's bounds. The link masses of example-robot-data's URDF are those Gaz et al.
#: identified (their Tables VIII-IX: 4.970684 kg for link 1...), so 5 % covers their
#: error, as for the UR5's CAD values; 0.5 kg and 2 cm on a 1 kg payload (the Panda
#: carries 3 kg); 2 mrad on each initial joint (calibration). Friction: 3 %, the most
#: that keeps the loop well damped: the controller cancels its nominal friction, so a
#: shortfall f d_j acts as negative damping f d_j / M_jj, and the wrist (joint 7) has
#: M_77 = 0.0067 kg m^2 with d_7 = 1.46 N m s/rad (the URDF has no motor armature):
#: f <= K_D M_77 / (4 d_7) = 0.034 at K_D = 30 (:func:`_arm_preset`'s rule).
PANDA_PRESET = {"payload_mass": 0.5, "payload_com": 0.02, "friction": 0.03,
                "link_mass": 0.05, "initial_joint": 0.002}
#: The Panda's computed-torque gains: a triple pole at 10 rad/s, K_P = 300 s^-2, so
#: sqrt(K_P) = 17 rad/s is the slowest natural frequency sqrt(K_j / M_jj) = 19 rad/s
#: (joint 2, ready pose) of Franka's example joint-impedance stiffness K = (600, 600, 600,
#: 600, 250, 150, 50) N m/rad (libfranka, examples/joint_impedance_control.cpp,
#: ``k_gains``); the other joints' are 22-87 rad/s.
PANDA_GAINS = ComputedTorqueGains.critically_damped(10.0)

#: The arms known by name, each a :class:`BuiltInArm`.
BUILT_IN_ARMS = {
    "ur5": BuiltInArm("ur_description/urdf/ur5_joint_limited_robot.urdf", "tool0", UR5_CASES,
                      UNCERTAINTY_PRESET, calibration=UR5_CALIBRATION),
    "panda": BuiltInArm("panda_description/urdf/panda.urdf", "panda_hand_tcp", PANDA_CASES,
                        PANDA_PRESET, PANDA_GAINS, PANDA_DAMPING),
}
