# A Python replica (the venv's torch, one thread) of one actor pass: MLP, segments padded
# into 7 fused LSTM calls, then either the outputs gathered back and the head applied
# ("gather then head", what the update does) or the head applied to the padded outputs
# and only the logits gathered back. Alternated 12 times. Run: .venv/bin/python docs/results/update/heads_before_gather.py
import torch, time, random
torch.set_num_threads(1); torch.manual_seed(0); random.seed(0)
T,B=128,32
l1=torch.nn.Linear(79,64); l2=torch.nn.Linear(64,64); lstm=torch.nn.LSTM(64,256); head=torch.nn.Linear(256,20)
obs=torch.randn(T,B,79)
segs=[]
for b in range(B):
    t=0
    while t<T:
        L=min(random.randint(3,50),T-t); segs.append((b,t,L)); t+=L
segs.sort(key=lambda s:-s[2])
buckets=[]; i=0
while i<len(segs):
    j=min(i+max(8,len(segs)//6),len(segs)); buckets.append(segs[i:j]); i=j
back=[None]*(T*B); off=0; calls=[]
for bk in buckets:
    L=bk[0][2]; rows=len(bk)
    idx=torch.full((L,rows),T*B,dtype=torch.long)
    for r,(b,t0,l) in enumerate(bk):
        for s in range(l):
            idx[s,r]=(t0+s)*B+b; back[(t0+s)*B+b]=off+s*rows+r
    calls.append((L,rows,idx.flatten())); off+=L*rows
back=torch.tensor(back); actions=torch.randint(0,20,(T*B,)); adv=torch.randn(T*B)
def step(first):
    x=torch.tanh(l2(torch.tanh(l1(obs))))
    flat=torch.cat([x.reshape(T*B,64),x.new_zeros(1,64)])
    outs=[]
    for L,rows,idx in calls:
        xi=flat.index_select(0,idx).view(L,rows,64)
        h=torch.zeros(1,rows,256)
        o,_=lstm(xi,(h,h)); outs.append(o.reshape(L*rows,256))
    if first: logits=head(torch.cat(outs)).index_select(0,back)
    else: logits=head(torch.cat(outs).index_select(0,back))
    lp=logits.log_softmax(-1).gather(-1,actions[:,None]).squeeze(-1)
    (-(lp*adv).mean()).backward()
for _ in range(3): step(False); step(True)
ta=tb=0
for r in range(12):
    t=time.time(); step(False); ta+=time.time()-t
    t=time.time(); step(True); tb+=time.time()-t
print("gather then head", ta/12, "head then gather", tb/12, "ratio", ta/tb)
