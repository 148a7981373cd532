"""Evaluation: closed-loop rollouts in the scene, module errors on recorded frames, overlays."""
