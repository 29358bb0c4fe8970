"""Paired statistics of the costate findings (learning-ablation, table-performance runs.csv)."""
import sys, math
import numpy as np, pandas as pd
from scipy import stats

def ci(x):
    x = np.asarray(x, float)
    if len(x) < 2: return float('nan')
    return stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))

def cell(x):
    """'mean +- ci [median] (d/n)' over seeds; mean inf when any run diverged."""
    x = np.asarray(x, float); d = int((~np.isfinite(x)).sum()); n = len(x)
    med = np.median(np.where(np.isfinite(x), x, np.inf))
    if d:
        return f"inf [{med:.3g}] ({d}/{n})" if np.isfinite(med) else f"inf [inf] ({d}/{n})"
    return f"{x.mean():.3g} +- {ci(x):.2g} [{med:.3g}] (0)"

def paired(a, b):
    """a - b paired by seed over seeds where both finite; 'diff +- ci (k/n pairs)'."""
    m = pd.concat([a, b], axis=1, keys=['a', 'b']).dropna()
    fin = np.isfinite(m.a) & np.isfinite(m.b)
    da = int((~np.isfinite(m.a)).sum()); db = int((~np.isfinite(m.b)).sum())
    d = (m.a - m.b)[fin]
    tag = f" (div {da}/{db})" if (da or db) else ""
    if len(d) < 2: return f"- ({len(d)} pairs){tag}"
    lo, hi = d.mean() - ci(d), d.mean() + ci(d)
    sig = "*" if (lo > 0 or hi < 0) else ""
    return f"{d.mean():+.3g} +- {ci(d):.2g}{sig}{'' if len(d)==len(m) else f' ({len(d)} pairs)'}{tag}"

def load(path):
    r = pd.read_csv(path)
    r['IAE'] = pd.to_numeric(r['IAE'], errors='coerce')
    r.loc[r.status == 'diverged', 'IAE'] = np.inf
    return r

def series(r, label, attack, M, beta):
    s = r[(r.controller == label) & (r.attack == attack) & (r.robots == M) & (np.isclose(r.beta.astype(float), beta))]
    return s.set_index('seed').IAE.sort_index()

def grid(r, labels, attacks, Ms, betas, fn, out):
    cols = [(M, b) for M in Ms for b in betas]
    for attack in attacks:
        out.append(f"\n{attack} attack\n")
        out.append("| row | " + " | ".join(f"M{M} b{b:g}" for M, b in cols) + " |")
        out.append("|---" * (len(cols) + 1) + "|")
        for lab, spec in labels.items():
            out.append(f"| {lab} | " + " | ".join(fn(r, spec, attack, M, b) for M, b in cols) + " |")

if __name__ == '__main__':
    which = sys.argv[1]
    out = []
    if which == 'ablation':
        r = load(sys.argv[2]); Ms = (2, 4); betas = (0.0, 0.5, 1.0); attacks = ('learned', 'linear')
        labels = ['dslc-costate-certificate', 'drhrl-costate-certificate', 'frozen-costate-certificate',
                  'frozen-drhrl-costate-certificate', 'dslc-costate-random', 'drhrl-costate-random', 'frozen-costate-random',
                  'dslc-certificate', 'drhrl-certificate', 'frozen-certificate', 'frozen-drhrl-certificate',
                  'dslc-nominal', 'drhrl-nominal', 'frozen-nominal', 'dslc-random', 'drhrl-random', 'frozen-random', 'lqr']
        out.append("## IAE: mean +- 95% CI half-width [median] (diverged)")
        grid(r, {l: l for l in labels}, attacks, Ms, betas, lambda r, l, a, M, b: cell(series(r, l, a, M, b)), out)
        pairs = {
            'Q1 costate dslc - its start (cert)': ('dslc-costate-certificate', 'frozen-costate-certificate'),
            'Q1 costate drhrl - its start (cert)': ('drhrl-costate-certificate', 'frozen-drhrl-costate-certificate'),
            'Q1 costate dslc - its start (random 0.5)': ('dslc-costate-random', 'frozen-costate-random'),
            'Q1 costate drhrl - its start (random 0.5)': ('drhrl-costate-random', 'frozen-costate-random'),
            'Q1 value dslc - its start (cert)': ('dslc-certificate', 'frozen-certificate'),
            'Q1 value drhrl - its start (cert)': ('drhrl-certificate', 'frozen-drhrl-certificate'),
            'Q1 value dslc - its start (random 0.5)': ('dslc-random', 'frozen-random'),
            'Q1 value drhrl - its start (random 0.5)': ('drhrl-random', 'frozen-random'),
            'Q1 value dslc - its start (nominal)': ('dslc-nominal', 'frozen-nominal'),
            'Q1 value drhrl - its start (nominal)': ('drhrl-nominal', 'frozen-nominal'),
            'Q2 costate dslc - drhrl (cert)': ('dslc-costate-certificate', 'drhrl-costate-certificate'),
            'Q2 costate dslc - drhrl (random)': ('dslc-costate-random', 'drhrl-costate-random'),
            'Q2 value dslc - drhrl (cert)': ('dslc-certificate', 'drhrl-certificate'),
            'Q2 value dslc - drhrl (random)': ('dslc-random', 'drhrl-random'),
            'Q2 costate starts: frozen - frozen-drhrl (cert)': ('frozen-costate-certificate', 'frozen-drhrl-costate-certificate'),
            'Q2 value starts: frozen - frozen-drhrl (cert)': ('frozen-certificate', 'frozen-drhrl-certificate'),
            'Q2 value dslc - drhrl (nominal)': ('dslc-nominal', 'drhrl-nominal'),
            'Q3 costate dslc (cert) - lqr': ('dslc-costate-certificate', 'lqr'),
            'Q3 costate drhrl (cert) - lqr': ('drhrl-costate-certificate', 'lqr'),
            'Q3 costate dslc (random) - lqr': ('dslc-costate-random', 'lqr'),
            'Q3 costate drhrl (random) - lqr': ('drhrl-costate-random', 'lqr'),
            'Q3 value dslc (cert) - lqr': ('dslc-certificate', 'lqr'),
            'Q3 value drhrl (cert) - lqr': ('drhrl-certificate', 'lqr'),
            'Q3 frozen-costate (cert) - lqr': ('frozen-costate-certificate', 'lqr'),
            'Q3 frozen value (cert) - lqr': ('frozen-certificate', 'lqr'),
            'costate dslc (cert) - value dslc (cert)': ('dslc-costate-certificate', 'dslc-certificate'),
        }
        out.append("\n## Paired differences by seed (a - b, mean +- 95% CI; * = CI excludes 0; div a/b)")
        grid(r, pairs, attacks, Ms, betas, lambda r, p, a, M, b: paired(series(r, p[0], a, M, b), series(r, p[1], a, M, b)), out)
    elif which == 'performance':
        r = load(sys.argv[2]); Ms = (2, 4, 6); betas = (0.0, 1.0)
        labels = sorted(r.controller.unique())
        out.append("## IAE: mean +- 95% CI half-width [median] (diverged)")
        grid(r, {l: l for l in labels}, ('learned',), Ms, betas, lambda r, l, a, M, b: cell(series(r, l, a, M, b)), out)
        pairs = {
            'costate dslc - its start (cert)': ('dslc-costate-certificate', 'frozen-costate-certificate'),
            'costate drhrl - its start (cert)': ('drhrl-costate-certificate', 'frozen-drhrl-costate-certificate'),
            'costate dslc - its start (random)': ('dslc-costate-random', 'frozen-costate-random'),
            'costate drhrl - its start (random)': ('drhrl-costate-random', 'frozen-costate-random'),
            'value dslc - its start (cert)': ('dslc', 'frozen'),
            'costate dslc - drhrl (cert)': ('dslc-costate-certificate', 'drhrl-costate-certificate'),
            'costate dslc - drhrl (random)': ('dslc-costate-random', 'drhrl-costate-random'),
            'value dslc - drhrl (cert)': ('dslc', 'drhrl'),
            'costate dslc (cert) - drmpc': ('dslc-costate-certificate', 'drmpc'),
            'costate drhrl (cert) - drmpc': ('drhrl-costate-certificate', 'drmpc'),
            'costate dslc (random) - drmpc': ('dslc-costate-random', 'drmpc'),
            'value dslc - drmpc': ('dslc', 'drmpc'),
            'value drhrl - drmpc': ('drhrl', 'drmpc'),
            'frozen (value cert) - drmpc': ('frozen', 'drmpc'),
        }
        out.append("\n## Paired differences by seed (a - b)")
        grid(r, pairs, ('learned',), Ms, betas, lambda r, p, a, M, b: paired(series(r, p[0], a, M, b), series(r, p[1], a, M, b)), out)
    print("\n".join(out))
