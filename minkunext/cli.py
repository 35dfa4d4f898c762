"""The ``minkunext`` command."""
from __future__ import annotations

import argparse
import sys
from typing import List, Optional


def _cmd_models(args: argparse.Namespace) -> int:
    from .models import create_model, list_models, model_entry
    for name in list_models():
        e = model_entry(name)
        n = sum(p.numel() for p in create_model(name).parameters())
        ar = f"{e.oxford_ar1:.1f}" if e.oxford_ar1 is not None else "-"
        print(f"{name:28s} {n / 1e6:8.2f} M  paper Oxford AR@1 {ar:>5s}  {e.description}")
    return 0


def _cmd_embed_smoke(args: argparse.Namespace) -> int:
    import torch

    from .data.toy import street_batch
    from .embedding import embed_clouds
    from .models import create_model
    torch.manual_seed(0)
    model = create_model(args.model)
    clouds = street_batch(args.clouds, 4096, seed=0)
    desc = embed_clouds(model, clouds, batch_size=args.clouds)
    print(f"{args.model} (untrained weights): {len(clouds)} generated clouds -> descriptors "
          f"{desc.shape}, first values {desc[0, :4].round(4).tolist()}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="minkunext", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("models", help="list the registered models with their sizes")
    p.set_defaults(func=_cmd_models)
    p = sub.add_parser("smoke", help="embed generated clouds with an untrained model")
    p.add_argument("--model", default="minkunext")
    p.add_argument("--clouds", type=int, default=4)
    p.set_defaults(func=_cmd_embed_smoke)
    return ap


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError) as e:
        print(f"minkunext {args.command}: error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
