#!/bin/bash
# One study over several Slurm nodes (docs/scaling.md). Submit with
#     sbatch studies/slurm_example.sbatch studies/paper_mc_10k.toml
# from a directory on a filesystem that the first node can write (process 0 alone writes).
#
# CPU nodes: one task per node; each task uses every core it is given as one JAX CPU device
# per core (ductjax/__init__.py).
#SBATCH --job-name=ductjax
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=32
#SBATCH --time=02:00:00
#SBATCH --output=ductjax-%j.log
#
# GPU nodes instead: one task per GPU, every task seeing all the node's GPUs; JAX's Slurm
# detection then gives task SLURM_LOCALID the GPU of that index.
##SBATCH --ntasks-per-node=4
##SBATCH --gpus-per-node=4
##SBATCH --cpus-per-task=8

set -euo pipefail
STUDY=${1:?usage: sbatch slurm_example.sbatch STUDY.toml}

# Run from the same software environment as your login node, e.g.
# source .venv/bin/activate
export PYTHONUNBUFFERED=1   # so that a dead task's last lines reach the log

# srun starts one process per task. With no --coordinator flags, `ductjax run` sees the
# Slurm step (SLURM_NTASKS > 1) and calls jax.distributed.initialize(), which finds the
# coordinator (the first node), the process count and each process's index itself.
# Rerunning the same command after a failure resumes from the committed chunks.
srun python -m ductjax run "$STUDY" --no-report
