"""Core layer: closed-loop systems, trajectories, sensitivities, tubes, uncertainty sets, sampling and Monte Carlo campaigns."""
