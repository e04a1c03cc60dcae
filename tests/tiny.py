"""The tiny training run that the suite's training tests share: one definition.

A run's compiled program depends on its model, objective and optimiser settings (not the
learning-rate schedule), batch size and image size (``graspformer_jax.training.programs``; the
run's length does not enter it: the learning rate is an input of the step); the suite compiles
each distinct program once (in process, and through the session's persistent compile cache for the
subprocesses). The tests that train therefore start from these settings unchanged and add only
what does not split the program (logging, TensorBoard, monitoring evaluation, the data)."""

# The suite's XLA:CPU flags (tests/conftest.py appends them to XLA_FLAGS): LLVM level 0 and the
# elemental emitters, both faster to compile for programs that run a few steps.
LLVM_O0 = "--xla_backend_optimization_level=0"
ELEMENTAL_EMITTERS = "--xla_cpu_use_fusion_emitters=false"
# The quick start's level instead of LLVM_O0 (tests/test_end_to_end.py): its 288 steps.
QUICK_START_LEVEL = "--xla_backend_optimization_level=1"

TINY = (
    "model=swin_test", "data.image_size=64", "data.batch_size=4", "data.eval_batch_size=4",
    "loop.steps=10", "loop.log_every=2", "loop.eval_every=4", "loop.checkpoint_every=4",
    "loop.keep_last=3", "loop.eval_candidates=20", "optim.warmup_steps=2",
)
# TINY without TensorBoard's event files: for tests that do not read them.
TINY_QUIET = (*TINY, "loop.tensorboard=false")
# TINY_QUIET on one offline rotation, for the runs that prepare their own data (CV, pretraining).
TINY_ONE_ROTATION = (*TINY_QUIET, "data.rotations=1")
# For the tests of what a study does with finished runs (sweeps, cross-validation, ensembles):
# 4 steps write one checkpoint (at step 4) and validate once instead of three times each; the
# program stays TINY's.
FOUR_STEPS = "loop.steps=4"


def as_set_args(overrides) -> list[str]:
    """``["a=1", "b=2"]`` -> ``["--set", "a=1", "--set", "b=2"]`` for the CLIs."""
    return [arg for item in overrides for arg in ("--set", item)]
