"""Evaluation: peer adapters (pink, mink), the comparison harness and benchmarks.

Never imported by the control core.
"""
