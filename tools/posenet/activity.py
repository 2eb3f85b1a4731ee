"""Which of a crate PoseNet's layers are alive (README, "Why PoseNet predicts a constant").

Loads the `posenet.*` tensors of a resflow checkpoint (the SPEC's network: ReLU, no norm)
into the same network in PyTorch, runs it on consecutive pairs of a `resflow synth` sequence
and prints, per layer, the fraction of active units, the fraction of channels active for some
pair, and the spread of the activations over the pairs; then the predicted translations.
    python activity.py RUN/phase1/best.safetensors DATA/sequences/01 128 64 [leaky_slope]
Needs torch, numpy, pillow, safetensors; not part of the crate's build.
"""
import sys, glob, numpy as np, torch, torch.nn as nn
from safetensors.torch import load_file
from PIL import Image

ck, seqdir, W, H = load_file(sys.argv[1]), sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
slope = float(sys.argv[5]) if len(sys.argv) > 5 else 0.0
layers, c = [], 6
for co, k in zip((16, 32, 64, 128, 256, 256, 256), (7, 5, 3, 3, 3, 3, 3)):
    layers += [nn.Conv2d(c, co, k, 2, k // 2), nn.LeakyReLU(slope) if slope > 0 else nn.ReLU()]
    c = co
net = nn.ModuleDict({'encoder': nn.Sequential(*layers), 'pred': nn.Conv2d(c, 6, 1)})
net.load_state_dict({k[len('posenet.'):]: v.float() for k, v in ck.items() if k.startswith('posenet.')})
imgs = sorted(glob.glob(seqdir + '/image_2/*.png'))[:20]
def load(p):
    a = np.asarray(Image.open(p).convert('RGB').resize((W, H), Image.BOX), dtype=np.float32)
    return torch.tensor(a).permute(2, 0, 1) / 255
h = torch.stack([torch.cat([load(imgs[i]), load(imgs[i + 1])]) for i in range(len(imgs) - 1)])
with torch.no_grad():
    for i, m in enumerate(net['encoder']):
        h = m(h)
        if isinstance(m, (nn.ReLU, nn.LeakyReLU)):
            alive = (h > 0).float().mean().item()
            channels = ((h > 0).float().mean(dim=(0, 2, 3)) > 0).float().mean().item()
            print(f'layer {i // 2}: {tuple(h.shape[1:])} active {alive:.3f}, channels ever active '
                  f'{channels:.3f}, std over pairs {h.std(0).mean().item():.2e}')
    p = net['pred'](h).mean(dim=(2, 3))
print('prediction per pair (first three numbers):')
print(np.round(p[:, :3].numpy(), 3))
