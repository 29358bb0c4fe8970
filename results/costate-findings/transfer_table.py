import glob, os, sys, math
import sys; sys.path.insert(0, str(__import__('pathlib').Path(__file__).parent))
import numpy as np, pandas as pd
from analyze import cell, paired
rows = []
for f in sorted(glob.glob('results/transfer-costate/runs/*/metrics.csv')):
    name = os.path.basename(os.path.dirname(f)); lab, s = name.rsplit('_s', 1)
    m = pd.read_csv(f).iloc[0]
    iae = float(m.IAE) if m.status == 'ok' else np.inf
    rows.append(dict(row=lab, seed=int(s), IAE=iae, status=m.status, compute_ms=m.compute_ms_median))
r = pd.DataFrame(rows)
r.to_csv('results/costate-findings/transfer_runs.csv', index=False)
S = lambda l: r[r.row == l].set_index('seed').IAE.sort_index()
order = ['lqr', 'dslc-costate-trained-certificate', 'start-costate-certificate-M2', 'frozen-costate-certificate-M100',
         'dslc-costate-trained-random', 'start-costate-random-M2', 'dslc-value-trained-certificate',
         'start-value-certificate-M2', 'frozen-value-certificate-M100']
print("| row | IAE mean +- CI [median] (diverged) | minus lqr (paired) | minus its 2-robot start (paired) |\n|---|---|---|---|")
start = {'dslc-costate-trained-certificate': 'start-costate-certificate-M2', 'dslc-costate-trained-random': 'start-costate-random-M2',
         'dslc-value-trained-certificate': 'start-value-certificate-M2'}
for l in order:
    if l not in set(r.row): continue
    print(f"| {l} | {cell(S(l))} | {paired(S(l), S('lqr')) if l != 'lqr' else ''} | {paired(S(l), S(start[l])) if l in start and start[l] in set(r.row) else ''} |")
