"""Bring your own URDF arm: tool tubes under an uncertain payload, checked by Monte Carlo.

``python examples/own_urdf.py [OUT_DIR] [URDF]`` (``pip install '.[urdf]'``; default: the UR5).
A run may poke out (here 1 of 20, by 16 %): the payload's moment m c is bilinear in (m, c).
"""
import json
import sys
from pathlib import Path

import numpy as np
import sensitube as st
from sensitube.robots import urdf

out = Path(sys.argv[1] if len(sys.argv) > 1 else "sensitube-out/examples")
path = sys.argv[2] if len(sys.argv) > 2 else urdf.ur5_path()
system, robot = urdf.make_urdf_system(path, friction=False, link_masses=False, compile=False)
q0, p = robot.rest_state(np.zeros(robot.n_joints)), robot.nominal_parameters()
reference = robot.reference(q0[:robot.n_joints], q0[:robot.n_joints] + 0.5, 1.0)  # 1 s move
uncertainty = robot.uncertainty(payload_mass=0.5, payload_com=0.02)  # kg, m
tip = st.output_sensitivity(system.propagate(q0, p, reference, 0.01, 150), robot.point_position())
tube = st.tube_radius(np.concatenate([tip.Pi_y, tip.Psi_y], -1), uncertainty.W)  # eq. (17)
d_p, d_q0 = uncertainty.sample(np.random.default_rng(0), 20)
runs = system.simulate(q0 + d_q0, p + d_p, reference, 0.01, 150, p_controller=p)
inside = np.all(np.abs(robot.positions(runs.q) - tip.y) <= tube + 1e-12, axis=(1, 2))
summary = {"robot": Path(path).name, "tip": robot.tip, "tube_max_mm": (1e3 * tube.max(0)).tolist(),
           "runs_inside": f"{inside.sum()} of {inside.size}"}
out.mkdir(parents=True, exist_ok=True)
(out / "own_urdf.json").write_text(json.dumps(summary, indent=1))
print(json.dumps(summary))
