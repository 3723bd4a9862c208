#!/usr/bin/env bash
# The one prepared check for a GPU machine (the `device` tool, when it is lent), run from the
# repository root: the `cuda`-marked tests, the MinkUNet step benchmark on CUDA (against
# spconv's CUDA build where it is importable: carry its wheel, e.g. spconv-cu120, in .whl/),
# and a short active run on CUDA on the committed kitti64 sample. About 5 minutes on an H100;
# each part has its own time limit, and a failing part is reported and the next one still runs.
#
#   bash benchmarks/gpu_check.sh            # figures in $OUT/gpu_check.txt (or benchmarks/results/)
#
# Without a GPU it stops at once with exit code 3 and says so. Exit code 1: a part failed.
set -uo pipefail

out_dir="${OUT:-benchmarks/results}"
report="$out_dir/gpu_check.txt"
python="${PYTHON:-python3}"

if ! command -v nvidia-smi >/dev/null 2>&1 || ! nvidia-smi -L >/dev/null 2>&1; then
    echo "gpu_check: no NVIDIA GPU here (nvidia-smi finds none); run it on a GPU machine" >&2
    exit 3
fi
if ! "$python" -c "import torch, sys; sys.exit(not torch.cuda.is_available())" 2>/dev/null; then
    echo "gpu_check: $python's torch sees no CUDA device" >&2
    exit 3
fi
mkdir -p "$out_dir"
if compgen -G ".whl/*.whl" >/dev/null; then  # packages the machine lacks, carried as wheels
    "$python" -m pip install -q --no-index --no-deps --target /tmp/pcal-site .whl/*.whl &&
        export PYTHONPATH="/tmp/pcal-site:${PYTHONPATH:-}"
fi
export PYTHONPATH=".:${PYTHONPATH:-}" PYTHONUNBUFFERED=1

failed=0
part() {  # part NAME SECONDS COMMAND...: run one part, its output into the report
    local name=$1 limit=$2
    shift 2
    echo "== $name" | tee -a "$report"
    local start=$SECONDS
    timeout "$limit" "$@" 2>&1 | tee -a "$report"
    local rc=${PIPESTATUS[0]}
    echo "== $name: exit $rc after $((SECONDS - start)) s" | tee -a "$report"
    [ "$rc" -eq 0 ] || failed=1
}

: >"$report"
nvidia-smi -L | tee -a "$report"
"$python" -c "import torch; print('torch', torch.__version__, torch.cuda.get_device_name())" |
    tee -a "$report"
part "cuda tests" 120 "$python" -m pytest -q -m cuda -p no:cacheprovider tests/test_train.py
part "step benchmark" 240 "$python" -m benchmarks.minkunet_step --device cuda \
    --widths 0.25 0.5 1.0 --runs 5 --pairs 1 --out "$out_dir/minkunet_step_cuda.json"
run=$(mktemp -d)
part "active run" 180 bash -c "
    $python -m cli.main convert --data data_samples/kitti64 --out $run/k_u \
        --format semantickitti --task syn2kitti >/dev/null &&
    $python -m cli.main train --setting al --data $run/k_u --out $run/al --device cuda \
        --width 0.5 --epochs 3 --batch-size 1 --rounds-every 1 --budget 3 --voxel-size 0.1 \
        --select-mode online --point-cap auto &&
    $python -m cli.main store-info --store $run/al/labels"
rm -rf "$run"
echo "gpu_check: report in $report" >&2
exit "$failed"
