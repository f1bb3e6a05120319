"""Compute-aware evaluation (paper §Metrics, §Complexity and Latency, Appendix "Evaluation Protocols" and
"Timing Protocol"): metrics usable on any LeRobot policy's rollouts, FLOP counting, and the evaluation runner."""
