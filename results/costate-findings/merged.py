import sys; sys.path.insert(0, str(__import__('pathlib').Path(__file__).parent))
import numpy as np, pandas as pd
from analyze import load, series, ci, paired
a = load('results/learning-ablation-costate/runs.csv')
p = load('results/table-performance-costate/runs.csv')
p['controller'] = p.controller.replace({'dslc': 'dslc-certificate', 'drhrl': 'drhrl-certificate', 'frozen': 'frozen-certificate'})
def c(x):
    x = np.asarray(x, float)
    if len(x) == 0: return '-'
    d = int((~np.isfinite(x)).sum()); med = np.median(np.where(np.isfinite(x), x, np.inf))
    f = lambda v: f"{v:.3g}" if np.isfinite(v) else "inf"
    if d: return f"inf [{f(med)}] ({d}/{len(x)})"
    return f"{f(x.mean())} +- {ci(x):.2g} [{f(med)}]"
rows = ['dslc-costate-certificate', 'drhrl-costate-certificate', 'frozen-costate-certificate', 'frozen-drhrl-costate-certificate',
        'dslc-costate-random', 'drhrl-costate-random', 'frozen-costate-random',
        'dslc-certificate', 'drhrl-certificate', 'frozen-certificate', 'frozen-drhrl-certificate',
        'dslc-nominal', 'drhrl-nominal', 'frozen-nominal', 'dslc-random', 'drhrl-random', 'frozen-random', 'lqr', 'drmpc']
def get(lab, att, M, b):
    s = series(a, lab, att, M, b)
    if len(s) == 0: s = series(p, lab, att, M, b)
    return s
for att, cols in (('learned', [(2, 0), (2, .5), (2, 1), (4, 0), (4, .5), (4, 1), (6, 0), (6, 1)]),
                  ('linear', [(2, 0), (2, .5), (2, 1), (4, 0), (4, .5), (4, 1)])):
    print(f"\n{att}\n\n| row | " + " | ".join(f"M{M} b{b:g}" for M, b in cols) + " |\n" + "|---" * (len(cols) + 1) + "|")
    for lab in rows:
        cells = [c(get(lab, att, M, b)) for M, b in cols]
        if all(x == '-' for x in cells): continue
        print(f"| {lab} | " + " | ".join(cells) + " |")
pairs = [('costate dslc - start (cert)', 'dslc-costate-certificate', 'frozen-costate-certificate'),
         ('costate drhrl - start (cert)', 'drhrl-costate-certificate', 'frozen-drhrl-costate-certificate'),
         ('costate dslc - start (random)', 'dslc-costate-random', 'frozen-costate-random'),
         ('value dslc - start (cert)', 'dslc-certificate', 'frozen-certificate'),
         ('value drhrl - start (cert)', 'drhrl-certificate', 'frozen-drhrl-certificate'),
         ('costate dslc - drhrl (cert)', 'dslc-costate-certificate', 'drhrl-costate-certificate'),
         ('costate starts dslc - drhrl (cert)', 'frozen-costate-certificate', 'frozen-drhrl-costate-certificate'),
         ('costate dslc - drhrl (random)', 'dslc-costate-random', 'drhrl-costate-random'),
         ('value dslc - drhrl (cert)', 'dslc-certificate', 'drhrl-certificate'),
         ('value starts dslc - drhrl (cert)', 'frozen-certificate', 'frozen-drhrl-certificate'),
         ('costate dslc (cert) - lqr', 'dslc-costate-certificate', 'lqr'),
         ('costate drhrl (cert) - lqr', 'drhrl-costate-certificate', 'lqr'),
         ('costate dslc (random) - lqr', 'dslc-costate-random', 'lqr'),
         ('costate drhrl (random) - lqr', 'drhrl-costate-random', 'lqr'),
         ('value dslc (cert) - lqr', 'dslc-certificate', 'lqr'),
         ('frozen costate (cert) - lqr', 'frozen-costate-certificate', 'lqr'),
         ('frozen value (cert) - lqr', 'frozen-certificate', 'lqr'),
         ('costate dslc (cert) - drmpc', 'dslc-costate-certificate', 'drmpc'),
         ('costate drhrl (cert) - drmpc', 'drhrl-costate-certificate', 'drmpc'),
         ('costate dslc (random) - drmpc', 'dslc-costate-random', 'drmpc'),
         ('value dslc (cert) - drmpc', 'dslc-certificate', 'drmpc'),
         ('value drhrl (cert) - drmpc', 'drhrl-certificate', 'drmpc'),
         ('frozen value (cert) - drmpc', 'frozen-certificate', 'drmpc')]
for att, cols in (('learned', [(2, .5), (2, 1), (4, .5), (4, 1), (6, 1)]), ('linear', [(2, .5), (2, 1), (4, .5), (4, 1)])):
    print(f"\npaired {att}\n\n| a - b | " + " | ".join(f"M{M} b{b:g}" for M, b in cols) + " |\n" + "|---" * (len(cols) + 1) + "|")
    for name, x, y in pairs:
        cells = []
        for M, b in cols:
            sx, sy = get(x, att, M, b), get(y, att, M, b)
            cells.append('-' if (len(sx) == 0 or len(sy) == 0) else paired(sx, sy))
        if all(v == '-' for v in cells): continue
        print(f"| {name} | " + " | ".join(cells) + " |")
