"""``p2v-vae``: train, export, plot (``python -m p2v_vae`` is the same).

Examples::

    p2v-vae train --train data/train --val data/val --out runs/paper            # paper config
    torchrun --nproc_per_node 8 -m p2v_vae train --train data/train --out runs/paper
    p2v-vae export runs/paper/checkpoints/step_000500000.pt --out models/paper --test-vectors
    p2v-vae plot runs/paper
"""

from __future__ import annotations

import argparse
import sys

from . import train as train_mod


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="p2v-vae", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train or resume a run (torchrun for several processes)")
    train_mod.add_arguments(t)
    e = sub.add_parser("export", help="checkpoint -> ONNX model folder")
    e.add_argument("checkpoint")
    e.add_argument("--out", required=True)
    e.add_argument("--stages", type=train_mod.parse_ints, default=None, help="default: the trained stages")
    e.add_argument("--test-vectors", action="store_true", help="also write the Rust test vectors")
    e.add_argument("--test-tokens", default=None, help="token file of the test vectors (default: synthetic sphere)")
    pl = sub.add_parser("plot", help="log.jsonl + val.jsonl -> loss.png")
    pl.add_argument("run")
    a = p.parse_args(argv)

    if a.command == "train":
        last = train_mod.train(train_mod.config_from_args(a), a.out, max_steps=a.max_steps, threads=a.threads)
        if last:
            print(f"done at step {last['step']}: loss {last['loss']:.4f}")
    elif a.command == "export":
        from pathlib import Path

        from .export import export_model, write_test_vectors

        model, ck = train_mod.load_model(a.checkpoint)
        stages = list(a.stages or ck["config"]["stages"])
        info = {"training": {"checkpoint": Path(a.checkpoint).name, "step": ck["step"], "config": ck["config"]}}
        out = export_model(model, a.out, stages, info)
        if a.test_vectors:
            write_test_vectors(model, out, stages, a.test_tokens)
        print(f"wrote {out}")
    elif a.command == "plot":
        from .plot import plot_run

        print(plot_run(a.run))
    return 0


if __name__ == "__main__":
    sys.exit(main())
