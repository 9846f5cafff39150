"""The coarse evaluation sizes the eval tests share (tests/test_eval.py, tests/test_stress.py):
one set of overrides, so both compile the same programs once per session."""

FAST = (
    "camera.width=32",
    "camera.height=20",
    "camera.noise=false",
    "fusion.voxel_m=0.05",
    "eval.n_trials=1",
    "eval.batch_size=5",
    "eval.max_picks=4",
    "eval.n_scenes=5",
)
