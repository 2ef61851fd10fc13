# The launcher of the two pretraining runs (data roots were /work/data/train_a and train_b on the training machine).
import sys, torch, json
torch.set_num_threads(int(sys.argv[3]))
from mono3r.data import PairDataset, DatasetMix
from mono3r.train import StageSpec, PairwiseTask, MonocularTask, TrainConfig, train
stage, out = sys.argv[1], sys.argv[2]
steps, budget = int(sys.argv[4]), float(sys.argv[5])
ds = DatasetMix([PairDataset(f"/work/data/{n}", resolution=(224,224), seed=0) for n in ("train_a","train_b")], seed=0)
print("pairs", len(ds), flush=True)
task = PairwiseTask(StageSpec(stage)) if stage=="pairwise" else MonocularTask(StageSpec(stage))
cfg = TrainConfig(out=out, steps=steps, batch_size=8, lr=3e-4, warmup=50, save_every=50, log_every=5, time_budget_s=budget)
r = train(task, ds, cfg, progress=False)
print(json.dumps({k: v for k, v in r.items() if k != "history"}), flush=True)
