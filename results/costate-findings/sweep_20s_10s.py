import sys; sys.path.insert(0, str(__import__('pathlib').Path(__file__).parent))
from analyze import load, series, paired
from analyze import ci
def c(x):
    x = np.asarray(x, float)
    d = int((~np.isfinite(x)).sum()); med = np.median(np.where(np.isfinite(x), x, np.inf))
    f = lambda v: f"{v:.3g}" if np.isfinite(v) else "inf"
    if d: return f"inf [{f(med)}] ({d}/{len(x)})"
    return f"{f(x.mean())} +- {ci(x):.2g} [{f(med)}]"
import numpy as np
print("| duration, init | M | dslc | drhrl | frozen (start) | lqr | dslc - start | drhrl - start | dslc - drhrl | dslc - lqr | drhrl - lqr |\n|---|---|---|---|---|---|---|---|---|---|---|")
for dur in ('20', '10'):
    for init in ('random', 'certificate'):
        r = load(f'results/sweep{dur}-costate-{init}/runs.csv')
        assert set(r[r.controller != 'lqr'].critic) == {'costate'}, r.critic.unique()
        assert set(r[r.controller != 'lqr'].init) == {init}, r.init.unique()
        for M in (2, 4):
            S = {k: series(r, k, 'learned', M, 0.5) for k in ('dslc', 'drhrl', 'frozen', 'lqr')}
            print(f"| {dur} s, {init} | {M} | " + " | ".join(c(S[k]) for k in ('dslc', 'drhrl', 'frozen', 'lqr')) + " | " +
                  " | ".join(paired(S[a], S[b]) for a, b in (('dslc', 'frozen'), ('drhrl', 'frozen'), ('dslc', 'drhrl'), ('dslc', 'lqr'), ('drhrl', 'lqr'))) + " |")
