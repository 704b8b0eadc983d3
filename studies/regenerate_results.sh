#!/usr/bin/env bash
# Every committed result under results/, regenerated from the committed code with the commands
# the README quotes (run from the repository root; about 23 min on the project's 2-core
# machine). `python studies/compare_results.py OLD.h5 NEW.h5` then shows what changed.
set -euo pipefail
T="/usr/bin/time -f %e_s_%MkB"

# The paper's nominal run (Figs. 6-7) and the Monte Carlo study with every analysis group.
python -m ductjax simulate studies/paper.toml
python -m ductjax run studies/paper_mc.toml --overwrite --no-report -q
$T python -m ductjax sensitivity studies/paper_mc.toml -q
$T python -m ductjax tune studies/paper_mc.toml -q
$T python -m ductjax gsa studies/paper_mc.toml -q
$T python -m ductjax worst-case studies/paper_mc.toml -q
$T python -m ductjax margin studies/paper_mc.toml -q
python -m ductjax report results/paper_mc/paper_mc.h5

python -m ductjax run studies/paper_nominal_mc.toml --overwrite -q
python -m ductjax run studies/paper_mc_10k.toml --overwrite --no-report -q
python -m ductjax run studies/paper_mc_sobol.toml --overwrite --no-report -q
python studies/qmc_widths.py
python -m ductjax run studies/rare_tuned.toml --overwrite --no-report -q
$T python -m ductjax rare studies/rare_tuned.toml -q
python -m ductjax report results/rare_tuned/rare_tuned.h5
python studies/scenarios.py
