#!/bin/bash
# Deploy 2-robot policies on 100 robots (beta 0.5, learned attack = the value DSLC's 2-robot attacker), seeds 0-4.
cd "$(git rev-parse --show-toplevel)"
export OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1
W="nice -n 10 workbench"
mkdir -p results/transfer-costate/runs
P=results/transfer-costate/policies; D=results/transfer-costate/runs
COMMON="--config results/costate-findings/configs/deploy.toml --robots 100 --beta 0.5 --attack learned --attack-policy $P/value_cert.npz --quiet --no-plot"
declare -A ROW
ROW[lqr]="--controller lqr"
ROW[dslc-costate-trained-certificate]="--controller dslc --critic costate --policy $P/costate_cert.npz --no-learn"
ROW[dslc-value-trained-certificate]="--controller dslc --policy $P/value_cert.npz --no-learn"
ROW[frozen-costate-certificate-M100]="--controller frozen --critic costate --init certificate"
ROW[start-costate-certificate-M2]="--controller dslc --critic costate --policy $P/costate_cert_start.npz --no-learn"
ROW[dslc-costate-trained-random]="--controller dslc --critic costate --policy $P/costate_rand.npz --no-learn"
ROW[frozen-value-certificate-M100]="--controller frozen --init certificate"
ROW[start-value-certificate-M2]="--controller dslc --policy $P/value_cert_start.npz --no-learn"
ROW[start-costate-random-M2]="--controller dslc --critic costate --policy $P/costate_rand_start.npz --no-learn"
for r in lqr dslc-costate-trained-certificate dslc-value-trained-certificate frozen-costate-certificate-M100 start-costate-certificate-M2 dslc-costate-trained-random frozen-value-certificate-M100 start-value-certificate-M2 start-costate-random-M2; do
  for s in 0 1 2 3 4; do
    out=$D/${r}_s$s
    [ -f $out/metrics.csv ] && continue
    t0=$(date +%s)
    $W run $COMMON ${ROW[$r]} --seed $s --out $out > $out.log 2>&1
    echo "$r s$s rc=$? $(( $(date +%s) - t0 )) s $(date +%T)"
  done
done
