"""The pure core: models, polynomials, the DGPC, simulator blocks, playout, supervisor, concealment,
clock estimator, codecs, impairment model, metrics, scenarios, forces. No Zenoh, no Rerun, no wall
clock, no subprocess, no socket (tests/test_layout.py enforces it)."""
