#!/usr/bin/env bash
# Every simulated study at its file's scale, one after the other, in the order that lets each reuse the
# most of the ones before it. Finished trials are never rerun, so the same command resumes an
# interrupted run (across sessions too). Extra arguments go to every sweep, e.g. --runs-dir DIR.
# Each study's wall time is appended to <runs dir>/run_all.times.tsv.
#   experiments/run_all.sh [--runs-dir DIR] [--scale paper]
#   ABLATIONS="python -m ablations.cli" experiments/run_all.sh     (another way to call the CLI)
set -euo pipefail
cd "$(dirname "$0")/.."
read -r -a ablations <<< "${ABLATIONS:-$( [ -x .venv/bin/ablations ] && echo .venv/bin/ablations || echo ablations )}"
runs_dir=${ABLATIONS_RUNS_DIR:-runs}
args=("$@")
for ((i = 0; i < ${#args[@]}; i++)); do
  [ "${args[i]}" = "--runs-dir" ] && runs_dir=${args[i + 1]:-$runs_dir}
done
mkdir -p "$runs_dir"
# The paper's studies, then the replicates that say how much of a small difference is noise, then the
# variants that test a likely cause where a finding did not reproduce (online labels for the angles study,
# longer training for the 10-fold claim).
STUDIES=(label_fraction sim_eval angles_sampled top_n
         label_fraction_decisive label_fraction_replicates label_fraction_replicate2
         top_n_replicates angles_sampled_replicates
         online_labels training_epochs teacher_steps paper_epochs)
for study in "${STUDIES[@]}"; do
  start=$(date +%s)
  "${ablations[@]}" sweep "experiments/$study.yaml" "$@"
  printf '%s\t%s\t%s\t%s\n' "$study" "$(date -u -d "@$start" +%FT%TZ)" "$(( $(date +%s) - start ))" \
    "$(git rev-parse --short HEAD 2>/dev/null || echo -)" >> "$runs_dir/run_all.times.tsv"
done
echo "all simulated studies done; wall times (s) in $runs_dir/run_all.times.tsv"
