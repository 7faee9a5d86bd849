"""Exploratory (not product code): the npe update (double DQN + imitation, batch 32, 48 px x 4 frames, one torch
thread) eager against torch.compile (inductor, CPU). `python docs/lab-notes/scripts/compile_update.py [compile]`
prints ms per update; docs/training.md (throughput) has the figures."""
import time, torch, sys
torch.set_num_threads(1)
from tello_npe.learn.network import NetworkConfig, QNetwork
import torch.nn.functional as F
cfg = NetworkConfig(image_size=48, frame_stack=4, conv_channels=(32,64), conv_kernels=(8,5), conv_strides=(4,2), goal_hidden=64, hidden=(256,256))
online, target = QNetwork(cfg), QNetwork(cfg)
online = online.to(memory_format=torch.channels_last); target = target.to(memory_format=torch.channels_last)
opt = torch.optim.Adam(online.parameters(), lr=1e-4, fused=True)
B=32
x = torch.rand(B,12,48,48).mul(255).contiguous(memory_format=torch.channels_last); x2 = x.clone()
g = torch.rand(B,2); g2=g.clone(); a = torch.randint(0,5,(B,2)); r=torch.rand(B); nd=torch.ones(B)
tgt = torch.softmax(torch.rand(B,2,5),-1)
def step(x,x2,g,g2,a,r,nd,tgt):
    with torch.no_grad():
        qn = online(x2,g2); qt = target(x2,g2)
    q_all = online(x,g)
    td = 0; im = 0
    for h,q in enumerate(q_all):
        best = qn[h].argmax(1,keepdim=True)
        y = r + 0.99*nd*qt[h].gather(1,best).squeeze(1)
        td = td + F.mse_loss(q.gather(1,a[:,h:h+1]).squeeze(1), y)
        im = im + F.cross_entropy(q/0.2, tgt[:,h])
    loss = 0.5*td + 0.5*im
    opt.zero_grad(set_to_none=True); loss.backward()
    torch.nn.utils.clip_grad_norm_(online.parameters(), 10.0, foreach=True); opt.step()
    return loss
def bench(fn, n=60):
    for _ in range(10): fn(x,x2,g,g2,a,r,nd,tgt)
    t=time.perf_counter()
    for _ in range(n): fn(x,x2,g,g2,a,r,nd,tgt)
    return (time.perf_counter()-t)/n*1000
print("eager ms", round(bench(step),2))
if sys.argv[1:] == ["compile"]:
    t0=time.perf_counter()
    cstep = torch.compile(step)
    cstep(x,x2,g,g2,a,r,nd,tgt)
    print("compile s", round(time.perf_counter()-t0,1))
    print("compiled ms", round(bench(cstep),2))
    print("eager ms", round(bench(step),2))
