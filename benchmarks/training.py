"""Training benchmark: wall time, env steps and updates to train an ensemble, and its quality checks.

    python -m benchmarks.training [--quick] [--seed S] [--threads N] [--out DIR]

--quick trains a tiny config in under a minute and checks only that learning happens: the
trained actor's mean subjective return over the prior beats the untrained actor's on the same
evaluation episodes. The last line of output is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from models.agent.bundle import save_bundle
from models.agent.networks import Actor
from models.agent.quality import quality_checks
from models.agent.td3 import EvalSet, config_to_dict, preset, train
from models.task.features import feature_dim
from models.task.spec import default_spec


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.training")
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--out", help="also write the trained bundle here")
    args = parser.parse_args(argv)
    spec = default_spec()
    cfg = preset("quick" if args.quick else "default", seed=args.seed, threads=args.threads)
    device = cfg.resolved_device()
    torch.manual_seed(cfg.seed)
    eval_set = EvalSet(spec, 512, cfg.seed + 1, device)
    untrained_return, untrained_success = eval_set.evaluate(Actor(feature_dim(spec), cfg.actor_hidden).to(device))

    t0 = time.monotonic()
    result = train(spec, cfg)
    train_s = time.monotonic() - t0
    trained_return, trained_success = eval_set.evaluate(result.actor)
    report = {
        "benchmark": "training",
        "preset": "quick" if args.quick else "default",
        "seed": cfg.seed,
        "device": str(device),
        "threads": torch.get_num_threads(),
        "wall_s": round(train_s, 1),
        "env_steps": result.env_steps,
        "updates": result.updates,
        "episodes": result.episodes,
        "untrained_return": untrained_return,
        "trained_return": trained_return,
        "untrained_success": untrained_success,
        "trained_success": trained_success,
        "learning_happened": trained_return > untrained_return,
        # Evaluations during training (model selection set): the warm start, then TD3.
        "warm_start_eval_return": result.history[0]["eval_return"] if result.history else None,
        "best_eval_return": max((h["eval_return"] for h in result.history), default=None),
        "last_eval_return": result.history[-1]["eval_return"] if result.history else None,
    }
    if not args.quick:
        t1 = time.monotonic()
        metrics = quality_checks(spec, result.actor.cpu(), seed=cfg.seed)
        perf = metrics["performance"]
        report.update(
            {
                "quality_s": round(time.monotonic() - t1, 1),
                "centre": perf["centre"],
                "prior": {k: v for k, v in perf["prior"].items()},
                "visible_components": [k for k, v in metrics["sensitivity"].items() if v["visible"]],
                "checks": metrics["checks"],
                "passed": metrics["passed"],
            }
        )
        if args.out:
            metrics["training"] = {
                "wall_s": result.wall_s,
                "updates": result.updates,
                "env_steps": result.env_steps,
                "episodes": result.episodes,
                "history": result.history,
            }
            save_bundle(
                args.out,
                spec,
                result.actor,
                name="firefly",
                training=config_to_dict(cfg),
                seed=cfg.seed,
                metrics=metrics,
            )
    print(json.dumps(report))
    return report


if __name__ == "__main__":
    main()
