import json, sys, glob, os
sys.path.insert(0, os.path.dirname(__file__))
from rescore import rescore
res = {(r["controller"], r["test"]): r for r in json.load(open(sys.argv[1]))}
worst = 0
for (c, t), r in sorted(res.items()):
    mine = rescore(r["log"])
    for k, v in mine.items():
        if k in r and r[k] is not None:
            d = abs(v - r[k])
            worst = max(worst, d)
            if d > 1e-9:
                print(c, t, k, "mine", v, "theirs", r[k])
print("worst abs diff", worst)
