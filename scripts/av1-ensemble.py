"""Offline check of ensembling AV1 forecasts: pools the six forecasts of several JSON
submissions (`prophnet-cli predict AV1/val --checkpoint M --out m.json`), aggregates them by
NMS (2 m) or by probability-weighted k-means of the endpoints (seeded by NMS; a cluster's
forecast is the weighted mean of its members), and scores minFDE_6 / MR_6 / minFDE_1
against the AGENT rows of AV1/val/<id>.csv. Usage: python3 scripts/av1-ensemble.py a.json b.json"""
import json, numpy as np, csv, sys, os
val = os.environ.get('AV1_VAL', os.path.expanduser('~/.cache/prophnet-av1/val'))
def load(p):
    d = json.load(open(p)); out = {}
    for sid, tracks in d.items():
        (t,) = tracks.values()
        out[sid] = [(p, np.array(tr)) for p, tr in zip(t['probabilities'], t['trajectories'])]
    return out
preds = [load(p) for p in sys.argv[1:]]
gt = {}
for sid in preds[0]:
    rows = [r for r in csv.DictReader(open(f'{val}/{sid}.csv')) if r['OBJECT_TYPE'] == 'AGENT']
    rows.sort(key=lambda r: float(r['TIMESTAMP']))
    gt[sid] = np.array([[float(r['X']), float(r['Y'])] for r in rows[20:50]])
def nms(cands, m=6, thr=2.0):
    cands = sorted(cands, key=lambda c: -c[0]); kept = []
    for c in cands:
        if len(kept) == m: break
        if not any(np.linalg.norm(c[1][-1] - k[1][-1]) <= thr for k in kept): kept.append(c)
    for c in cands:
        if len(kept) == m: break
        if not any(c is k for k in kept): kept.append(c)
    return kept
def kmeans(cands, m=6, iters=5):
    # weighted k-means on endpoints, seeded by NMS; each cluster's forecast = the
    # probability-weighted mean trajectory of its members, probability = their sum
    seeds = nms(cands, m)
    centers = np.array([s[1][-1] for s in seeds])
    P = np.array([c[0] for c in cands]); T = np.stack([c[1] for c in cands]); E = T[:, -1]
    for _ in range(iters):
        a = np.argmin(((E[:, None] - centers[None]) ** 2).sum(-1), 1)
        centers = np.array([ (P[a==j,None]*E[a==j]).sum(0)/P[a==j].sum() if (a==j).any() else centers[j] for j in range(m)])
    out = []
    for j in range(m):
        if (a == j).any():
            w = P[a == j]; out.append((w.sum(), (w[:, None, None] * T[a == j]).sum(0) / w.sum()))
    return out
for name, sets, agg in [('model0', [preds[0]], None), ('pooled-nms', preds, nms), ('pooled-kmeans', preds, kmeans), ('model0-kmeans', [preds[0]], kmeans)]:
    f6 = []; mr = []; f1 = []
    for sid, g in gt.items():
        cands = [(p / len(sets), t) for s in sets for (p, t) in s[sid]]
        kept = agg(cands) if agg else cands
        fde = [np.linalg.norm(t[-1] - g[-1]) for _, t in kept]
        f6.append(min(fde)); mr.append(min(fde) > 2.0)
        f1.append(fde[int(np.argmax([p for p, _ in kept]))])
    print(f'{name}: minFDE_6 {np.mean(f6):.3f} MR_6 {np.mean(mr):.3f} minFDE_1 {np.mean(f1):.3f}')
