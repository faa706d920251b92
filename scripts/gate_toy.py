"""MoPE's gate on a toy stream with a known answer: which training schedule makes it route.

Three tasks on distinct input clusters (the input identifies the task), each with its own
nonlinear target; 2000 samples per task, a 200-sample reservoir of the history (~10 % of a task:
the driving runs keep 10k of 50k), 600 Adam steps per task at batch 128, columns of 32x32.
Success on a task = share of its 300 test inputs with squared action error < 0.01. Per variant,
mean over seeds 0-2: final average success, forgetting (Chaudhry), R[j, j], R[T-1, j], and after the
last task the routing accuracy (argmax expert trained on the task or later) and the own-expert
share (argmax = the task's own expert).

    python scripts/gate_toy.py                      # every variant (~1-3 min each on a loaded 2-core machine)
    python scripts/gate_toy.py pen "mope split weighted h=.5"
"""
import sys, json, itertools
import numpy as np, torch
from tensordict import TensorDict
from mope.cl_baselines import fit_task
from mope.methods import make_method
from mope.cl_baselines.train import forward
from mope.modules import make_policy
from mope.replay import ContinualReplay
from mope import metrics
from mope.replay.synthetic import cluster_stream

OBS, ACT = 32, 2
def stream(seed, n_train=2000, n_test=300):
    return cluster_stream(seed, n_train, n_test, obs_dim=OBS, action_dim=ACT, mu_scale=0.5, spread=0.2, gain=6.0)

def run(seed, policy_kw, method_kw, name="mope", steps=600, history=200):
    torch.manual_seed(seed)
    train, test = stream(seed)
    policy = make_policy("mope" if name == "mope" else "pen", OBS, ACT, hidden_sizes=[32, 32], **policy_kw)
    method = make_method(name, seed=seed, **method_kw)
    replay = ContinualReplay(history_size=history, seed=seed)
    R = np.zeros((3, 3)); route = np.zeros((3, 3)); own = np.zeros((3, 3))
    for t in range(3):
        cur = replay.task_buffer(t, train[t])
        policy = method.before_task(t, policy)
        fit_task(policy, method, method.train_data(t, cur, replay.history if len(replay.history) else None), steps=steps, batch_size=128, lr=1e-3)
        method.after_task(t, policy, cur); replay.add_to_history(t)
        policy.eval()
        with torch.no_grad():
            for j in range(3):
                out = forward(policy, test[j])
                err = (out["action"] - test[j]["action"]).pow(2).sum(-1)
                R[t, j] = float((err < 0.01).float().mean())
                if "gate_weights" in out.keys():
                    am = out["gate_weights"].argmax(-1)
                    route[t, j] = float((am >= j).float().mean()) if j <= t else np.nan
                    own[t, j] = float((am == j).float().mean()) if j <= t else np.nan
        policy.train()
    return R, route, own

variants = {  # every MoPE option spelled out, so a later change of the defaults leaves each row as named
  "pen": ("pen", {}, {"history_ratio": None}),
  "mope joint/weighted (old default)": ("mope", {}, {"schedule": "joint", "loss": "weighted", "history_ratio": None}),
  "mope joint/mixed actions-gate raw-mix": ("mope", {"gate_input": "actions", "mix": "raw"},
                                            {"schedule": "joint", "loss": "mixed", "history_ratio": None}),
  "mope split weighted h=.5": ("mope", {}, {"schedule": "split", "loss": "weighted", "history_ratio": 0.5}),
  "mope split mixed h=.5": ("mope", {}, {"schedule": "split", "loss": "mixed", "history_ratio": 0.5}),
  "mope phased weighted h=.5": ("mope", {}, {"schedule": "phased", "loss": "weighted", "history_ratio": 0.5}),
  "mope phased mixed h=.5": ("mope", {}, {"schedule": "phased", "loss": "mixed", "history_ratio": 0.5}),
  "mope split weighted h=.5 prior.02": ("mope", {"new_expert_prior": 0.02},
                                        {"schedule": "split", "loss": "weighted", "history_ratio": 0.5}),
  "mope split weighted uniform": ("mope", {}, {"schedule": "split", "loss": "weighted", "history_ratio": None}),
  "mope split classify uniform": ("mope", {}, {"schedule": "split", "loss": "classify", "history_ratio": None}),
  "mope split classify h=.5": ("mope", {}, {"schedule": "split", "loss": "classify", "history_ratio": 0.5}),
  "mope split classify uniform top1": ("mope", {"routing": "top1"},
                                       {"schedule": "split", "loss": "classify", "history_ratio": None}),
  "mope split task uniform": ("mope", {}, {"schedule": "split", "loss": "task", "history_ratio": None}),
  "mope split task uniform top1": ("mope", {"routing": "top1"},
                                   {"schedule": "split", "loss": "task", "history_ratio": None}),
  "mope split task uniform top1 balanced": ("mope", {"routing": "top1"},
                                            {"schedule": "split", "loss": "task", "gate_balance": True, "history_ratio": None}),
  "mope split weighted uniform top1": ("mope", {"routing": "top1"},
                                       {"schedule": "split", "loss": "weighted", "history_ratio": None}),
}
def main():
    sel = sys.argv[1:] or list(variants)
    for v in sel:
        name, pk, mk = variants[v]
        rows = [run(s, pk, mk, name) for s in range(3)]
        R = np.mean([r[0] for r in rows], 0)
        ro = np.mean([r[1][-1] for r in rows], 0)  # after the last task every scenario has been a task
        ow = np.mean([r[2][-1] for r in rows], 0)
        fin = [metrics.final_success(r[0]) for r in rows]; fg = [metrics.forgetting(r[0]) for r in rows]
        print(f"{v:40s} final {np.mean(fin):.3f}±{np.std(fin):.3f} forget {np.mean(fg):.3f}  diag {np.round(np.diag(R),2)} last {np.round(R[-1],2)}"
              + (f" routing {np.round(ro, 2)} own {np.round(ow, 2)}" if name=="mope" else ""), flush=True)


if __name__ == "__main__":
    main()
