"""Training: stage 1 (single-frame discrete pretraining), stage 2 (multi-frame post-training) and
finetuning, chosen by the config file.

    python train.py --config configs/post_train.py:tiny --workdir runs/tiny --config.optim.lr=2e-5

Rerunning with the same --workdir resumes from its latest checkpoint. SIGTERM saves, then exits.
Multi-host: pass --distributed to call jax.distributed.initialize() (each host reads its own data).
"""

import json
import sys

from absl import flags, logging
from ml_collections import config_flags

from cronus_jax.cli import run

_CONFIG = config_flags.DEFINE_config_file("config", None, "Config file and variant, e.g. configs/post_train.py:tiny.")
_WORKDIR = flags.DEFINE_string("workdir", None, "Where checkpoints, TensorBoard logs and assets go.")
_DISTRIBUTED = flags.DEFINE_bool("distributed", False, "Call jax.distributed.initialize() first (multi-host); "
                                  "without the three flags below it detects the cluster (TPU, Slurm, Open MPI).")
_COORDINATOR = flags.DEFINE_string("coordinator_address", None, "host:port of process 0, with --distributed")
_NUM_PROCESSES = flags.DEFINE_integer("num_processes", None, "how many processes, with --distributed")
_PROCESS_ID = flags.DEFINE_integer("process_id", None, "this process's index, with --distributed")
_PROGRESS = flags.DEFINE_bool("progress", True, "Show a progress bar with ETA.")


def main(argv):
    del argv
    if _CONFIG.value is None or not _WORKDIR.value:
        print("error: --config and --workdir are required, e.g. "
              "python train.py --config configs/post_train.py:tiny --workdir runs/tiny", file=sys.stderr)
        sys.exit(2)
    import jax

    logging.set_verbosity(logging.WARNING)  # orbax logs every save at INFO
    if _DISTRIBUTED.value:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")  # CPU-only processes talk over gloo
        jax.distributed.initialize(_COORDINATOR.value, _NUM_PROCESSES.value, _PROCESS_ID.value)
    from cronus_jax.train.loop import TrainingDiverged, train

    try:
        metrics = train(_CONFIG.value, _WORKDIR.value, progress=_PROGRESS.value)
    except TrainingDiverged as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(3)
    print(json.dumps(metrics))


if __name__ == "__main__":
    run(main)
