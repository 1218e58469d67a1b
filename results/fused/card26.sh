#!/bin/bash
# Issue 26's figures on one card, in one device call (part 1: forward dynamics, the closed loops, parity, then the
# tuning iteration on the MJX and fused plants in the time left; part 2: the tuning iteration, then the Cartesian
# tangent kernel with its MJX reference). Run from the copy's root on the device:
#   bash results/fused/card26.sh 1      (rows to $OUT/kernel.jsonl as they come; $OUT/refs.npz)
# Needs the cp312 wheels in $WHL (default ../../.whl) and the prebuilt kernels in $PWD/.kcache.
set -u
part=${1:-1}
mkdir -p /tmp/site
python -m pip install -q --no-deps --target /tmp/site ${WHL:-../../.whl}/*.whl 2>&1 | grep -v WARNING | tail -2
export PYTHONPATH=$PWD:/tmp/site GEN3JAX_NATIVE_CACHE_DIR=$PWD/.kcache
nvidia-smi --query-gpu=name,driver_version,clocks.sm --format=csv,noheader > $OUT/gpu.txt 2>&1
python -c "import jax, mujoco; print(jax.__version__, mujoco.__version__, jax.devices())" >> $OUT/gpu.txt 2>&1
if [ "$part" = 1 ]; then
  timeout 290 python results/fused/kernel26_ref.py loop 2>&1 | tail -n 40 > $OUT/ref_loop.log
  timeout 60 python results/fused/kernel26_ref.py fmad 2>&1 | tail -n 20 > $OUT/ref_fmad.log
  KERNEL_REFS=$OUT/refs.npz KERNEL_TRACES=joint_loop_float32,joint_loop_float64 \
    KERNEL_SKIP=tune_iteration,tangents_vs_xla timeout 200 python results/fused/kernel26.py 2>&1 | tail -n 40 \
    > $OUT/kernel_loop.log
  left=$((570 - SECONDS))
  [ $left -gt 30 ] && timeout $left python results/fused/kernel26_ref.py tune 2>&1 | tail -n 40 > $OUT/ref_tune.log
elif [ "$part" = 3 ]; then  # the tuning iteration alone, the two plants' compiles side by side (16 cores)
  for ph in fused mjx; do
    TUNE_PHYSICS=$ph timeout 430 python results/fused/kernel26_ref.py tune > $OUT/ref_tune_$ph.log 2>&1 &
  done
  wait
else
  timeout 330 python results/fused/kernel26_ref.py tune 2>&1 | tail -n 40 > $OUT/ref_tune.log
  timeout 120 python results/fused/kernel26_ref.py tuneref 2>&1 | tail -n 20 > $OUT/ref_tuneref.log
  KERNEL_REFS=$OUT/refs.npz KERNEL_TRACES=cartesian_tangents_f32 KERNEL_SKIP=closed_loop,float64_parity,tangents_vs_xla \
    timeout 200 python results/fused/kernel26.py 2>&1 | tail -n 40 > $OUT/kernel_tune.log
fi
exit 0
