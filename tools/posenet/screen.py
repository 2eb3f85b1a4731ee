"""Screens PoseNet variants in PyTorch (README, "Why PoseNet predicts a constant").

Supervised by the true motion (an upper bound on what the photometric loss can teach), pairs
reversed with probability --reverse, Adam; prints the mean per-frame translation error (% of
the motion) on held-out constant- and varied-speed sequences and the spread of t_z over one of
them (0 = a constant output). Data: `resflow synth` odometry layouts, e.g.
    resflow synth --out train --pairs 0 --sequences 40 --frames 20 --width 128 --height 64 --seed 7
    resflow synth --out const --pairs 0 --sequences 3 --frames 60 --width 128 --height 64 --seed 4242
    resflow synth --out varied --pairs 0 --sequences 3 --frames 60 --width 128 --height 64 --seed 4244 --speed-profile varied
    python screen.py --train train --const const --varied varied --steps 3000 --batch 4 --cv 3 --norm gn
Needs torch, numpy, pillow; not part of the crate's build.
"""
import glob, argparse, numpy as np, torch, torch.nn as nn
from PIL import Image
ap = argparse.ArgumentParser()
ap.add_argument('--train', required=True)
ap.add_argument('--const', required=True)
ap.add_argument('--varied', required=True)
ap.add_argument('--norm', default='none')      # none | gn | bn
ap.add_argument('--act', default='relu')       # relu | leaky
ap.add_argument('--lr', type=float, default=1e-3)
ap.add_argument('--steps', type=int, default=300)
ap.add_argument('--batch', type=int, default=2)
ap.add_argument('--reverse', type=float, default=0.5)
ap.add_argument('--scale', type=float, default=1.0)
ap.add_argument('--init', default='xavier')
ap.add_argument('--center', type=int, default=0)
ap.add_argument('--seed', type=int, default=0)
ap.add_argument('--cv', type=int, default=0)      # cost-volume radius (0 = off), at 1/2 resolution
ap.add_argument('--coord', type=int, default=0)
ap.add_argument('--l2', type=int, default=0)
ap.add_argument('--cvsoft', type=float, default=0)  # softmax temperature of the crate's cost volume (0 = raw costs x10)
a = ap.parse_args()
torch.manual_seed(a.seed); rng = np.random.default_rng(a.seed)
torch.set_num_threads(1)
W, H = 128, 64
def load_img(p): return np.asarray(Image.open(p).convert('RGB'), dtype=np.float32).transpose(2,0,1)/255
def load_poses(p):
    m = np.loadtxt(p).reshape(-1,3,4); T = np.tile(np.eye(4), (len(m),1,1)); T[:,:3,:] = m; return T
def vec(T):  # 6-vector of a 4x4: translation, small-angle rotation (rx, ry, rz) from R
    R = T[:3,:3]; return np.array([*T[:3,3], (R[2,1]-R[1,2])/2, (R[0,2]-R[2,0])/2, (R[1,0]-R[0,1])/2], dtype=np.float32)
def load_set(root):
    seqs = []
    for s in sorted(glob.glob(root + '/sequences/*')):
        imgs = np.stack([load_img(p) for p in sorted(glob.glob(s + '/image_2/*.png'))])
        P = load_poses(root + '/poses/' + s.split('/')[-1] + '.txt')
        rel = [np.linalg.inv(P[i+1]) @ P[i] for i in range(len(P)-1)]
        seqs.append((imgs, rel))
    return seqs
train = load_set(a.train)
tests = {'const': load_set(a.const), 'varied': load_set(a.varied)}
CH, K = (16, 32, 64, 128, 256, 256, 256), (7, 5, 3, 3, 3, 3, 3)
layers = []; c = 6 + (2*a.cv+1)**2 * (a.cv > 0) + 2*a.coord
for co, k in zip(CH, K):
    layers.append(nn.Conv2d(c, co, k, 2, k//2, bias=(a.norm == 'none')))
    if a.norm == 'gn': layers.append(nn.GroupNorm(4, co))
    if a.norm == 'bn': layers.append(nn.BatchNorm2d(co))
    layers.append(nn.LeakyReLU(0.1) if a.act == 'leaky' else nn.ReLU())
    c = co
enc = nn.Sequential(*layers); pred = nn.Conv2d(c, 6, 1)
for m in list(enc) + [pred]:
    if isinstance(m, nn.Conv2d):
        (nn.init.xavier_uniform_ if a.init == 'xavier' else (lambda w: nn.init.kaiming_uniform_(w, nonlinearity='relu')))(m.weight)
        if m.bias is not None: nn.init.zeros_(m.bias)
params = list(enc.parameters()) + list(pred.parameters())
opt = torch.optim.Adam(params, lr=a.lr)
import torch.nn.functional as F
def cost_volume(x, r):
    t, s = F.avg_pool2d(x[:, :3], 2), F.avg_pool2d(x[:, 3:], 2)
    sp = F.pad(s, (r, r, r, r), mode='replicate'); h, w = t.shape[2:]
    if a.cvsoft: sp = F.pad(s, (r, r, r, r))
    cs = [(t - sp[:, :, r+dy:r+dy+h, r+dx:r+dx+w]).abs().mean(1, keepdim=True) for dy in range(-r, r+1) for dx in range(-r, r+1)]
    c = torch.cat(cs, 1)
    if a.cvsoft:
        c = F.avg_pool2d(F.pad(c, (1, 1, 1, 1), mode='reflect'), 3, 1)
        c = torch.softmax(-c / a.cvsoft, 1) / 10
    return F.interpolate(c, scale_factor=2, mode='nearest')
def net(x):
    if a.center: x = x*2-1
    extra = []
    if a.cv: extra.append(cost_volume(x, a.cv) * 10)
    if a.coord:
        n, _, h, w = x.shape
        yy, xx = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing='ij')
        extra += [xx.expand(n, 1, h, w), yy.expand(n, 1, h, w)]
    x = torch.cat([x] + extra, 1)
    return pred(enc(x)).mean(dim=(2,3)) * a.scale
w = torch.tensor([1,1,1,10,10,10.])
for step in range(a.steps):
    xs, ys = [], []
    for _ in range(a.batch):
        imgs, rel = train[rng.integers(len(train))]; i = rng.integers(len(rel))
        x = np.concatenate([imgs[i], imgs[i+1]]); y = vec(rel[i])
        if rng.random() < a.reverse: x = np.concatenate([imgs[i+1], imgs[i]]); y = vec(np.linalg.inv(rel[i]))
        xs.append(x); ys.append(y)
    enc.train(); out = net(torch.tensor(np.stack(xs)))
    d = (out - torch.tensor(np.stack(ys))) * w
    loss = (d*d).mean() if a.l2 else d.abs().mean()
    opt.zero_grad(); loss.backward(); opt.step()
enc.eval()
res = []
with torch.no_grad():
    for name, seqs in tests.items():
        errs = []
        for imgs, rel in seqs:
            x = torch.tensor(np.stack([np.concatenate([imgs[i], imgs[i+1]]) for i in range(len(rel))]))
            p = net(x).numpy()
            for i, T in enumerate(rel):
                t = T[:3,3]
                if np.linalg.norm(t) >= 0.01: errs.append(np.linalg.norm(p[i,:3] - t) / np.linalg.norm(t))
            # also reversed
        res.append(f'{name} {100*np.mean(errs):.1f}%')
    # the spread of t_z over one varied-speed sequence (0 = one number for every frame)
    imgs, rel = tests['varied'][min(1, len(tests['varied']) - 1)]
    x = torch.tensor(np.stack([np.concatenate([imgs[i], imgs[i+1]]) for i in range(len(rel))]))
    tz = net(x)[:, 2].numpy()
print(vars(a)); print('  ', ' | '.join(res), '| tz spread', f'{tz.std():.3f}', '| last loss', f'{loss.item():.3f}')
