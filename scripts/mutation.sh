#!/usr/bin/env bash
# Mutation testing of the modules whose headline claims the tests must guard (docs/MUTATION.md):
#   variants   stage4_localize/variants.py       against the stage-4 tests
#   key        neurocs/run/pipeline.py: kitti_identity, stage_keys; neurocs/run/config.py: config_hash
#              against tests/test_cache_key.py (+ the pipeline-frame and config tests)
#   evaluation neurocs/evaluation.py's AP / difficulty / overlap functions (_ignore_masks, _precision_curves,
#              _ap11, _ap40, min_overlaps_for, _image_blocks; not its file reading, tables and plots) against
#              tests/test_evaluation.py; `evaluate`: the driver evaluate() (424 mutants, ~1 h on 2 cores).
#              mutmut does not mutate decorated functions, i.e. the numba matching kernels: `kernels` runs
#              hand-written mutants of those instead
#
#   scripts/mutation.sh [variants|key|evaluation|kernels|evaluate ...]      (default: all; make mutation)
#
# mutmut (>= 3.3, `pip install -e .[mutation]`) runs in a scratch copy of the working tree's tracked files
# (REV=<commit> for a commit instead), one copy per module under ${MUTATION_DIR:-/tmp/neurocs-mutation}, with
# its own setup.cfg [mutmut] section, so the working tree is never modified. Each run is niced; results
# (mutmut's per-mutant verdicts) are printed and kept in <copy>/results.txt.
set -euo pipefail
cd "$(dirname "$0")/.."
REPO=$(pwd)
PY=${PYTHON:-$REPO/.venv/bin/python}
MUTMUT=${MUTMUT:-$(dirname "$PY")/mutmut}
OUT=${MUTATION_DIR:-/tmp/neurocs-mutation}
[ -x "$MUTMUT" ] || { echo "mutation: $MUTMUT not found: pip install -e '.[mutation]'" >&2; exit 1; }
SOURCES="neurocs stage1_shape stage2_labels stage3_student stage4_localize"
# variants.py against its unit tests (seconds each); the stage-4 runs of tests/test_stage4.py and
# tests/test_stage4_ivw.py (10-60 s each) would make the run hours long on 2 shared cores
VARIANT_TESTS="tests/test_stage4_analysis.py tests/test_stage4_edges.py \
tests/test_stage4_ivw.py::test_ivw_hand_case_boxes_score_gate_counts_and_weights \
tests/test_stage4_ivw.py::test_ivw_gate_sits_between_2_and_4_combined_sigma"

scratch() {   # scratch NAME -> a fresh copy of the tracked files (working tree, or REV) in $OUT/NAME
  local d="$OUT/$1"
  rm -rf "$d" && mkdir -p "$d"
  if [ -n "${REV:-}" ]; then
    git archive "$REV" | tar -x -C "$d"
  else
    git ls-files -z | xargs -0 cp --parents -t "$d"
  fi
  echo "$d"
}

config() {    # config DIR ONLY_MUTATE TESTS...: the [mutmut] section of that copy
  local d=$1 only=$2; shift 2
  {
    echo "[mutmut]"
    echo "source_paths ="; for s in $SOURCES; do echo "    $s"; done
    echo "only_mutate ="; for o in $only; do echo "    $o"; done
    echo "pytest_add_cli_args_test_selection ="; for t in "$@"; do echo "    $t"; done
    echo "also_copy ="; for a in pipeline.yaml configs scripts docs README.md Makefile; do echo "    $a"; done
    echo "pytest_add_cli_args ="; echo "    -p"; echo "    no:cacheprovider"; echo "    -x"
    echo "process_isolation = ${MUTMUT_ISOLATION:-forkserver}"
  } > "$d/setup.cfg"
}

run_mutmut() {   # run_mutmut NAME ONLY_MUTATE "TESTS" [MUTANT_PATTERNS...]
  local name=$1 only=$2 tests=$3; shift 3
  local d; d=$(scratch "$name")
  # shellcheck disable=SC2086
  config "$d" "$only" $tests
  echo "== mutation $name: $only against $tests ${*:+(mutants $*)}"
  (cd "$d" && nice -n 10 "$MUTMUT" run "$@" > run.log 2>&1 || true)
  (cd "$d" && "$MUTMUT" results --all true > results.txt 2>&1 || "$MUTMUT" results > results.txt 2>&1 || true)
  "$PY" "$REPO/scripts/mutation_summary.py" "$d/results.txt" "$@"
}

run_kernels() {   # hand-written mutants of the numba kernels of neurocs/evaluation.py (mutmut skips them)
  local d; d=$(scratch kernels)
  echo "== mutation kernels: hand-written mutants of the decorated (numba) functions of neurocs/evaluation.py"
  (cd "$d" && nice -n 10 "$PY" "$REPO/scripts/mutation_kernels.py" neurocs/evaluation.py tests/test_evaluation.py)
}

targets=("$@"); [ ${#targets[@]} -gt 0 ] || targets=(variants key evaluation kernels evaluate)
for t in "${targets[@]}"; do
  case $t in
    variants)   run_mutmut variants stage4_localize/variants.py "$VARIANT_TESTS" ;;
    key)        run_mutmut key "neurocs/run/pipeline.py neurocs/run/config.py" \
                  "tests/test_cache_key.py tests/test_pipeline_frame.py tests/test_config.py" \
                  "neurocs.run.pipeline.x_kitti_identity*" "neurocs.run.pipeline.x_stage_keys*" "neurocs.run.config.x_config_hash*" ;;
    evaluation) run_mutmut evaluation neurocs/evaluation.py "tests/test_evaluation.py" \
                  "neurocs.evaluation.x__ignore_masks*" "neurocs.evaluation.x__precision_curves*" \
                  "neurocs.evaluation.x__ap11*" "neurocs.evaluation.x__ap40*" "neurocs.evaluation.x_min_overlaps_for*" \
                  "neurocs.evaluation.x__image_blocks*" ;;
    evaluate)   run_mutmut evaluate neurocs/evaluation.py "tests/test_evaluation.py" "neurocs.evaluation.x_evaluate__*" ;;
    kernels)    run_kernels ;;
    *) echo "mutation: unknown target $t (variants, key, evaluation, kernels, evaluate)" >&2; exit 2 ;;
  esac
done
