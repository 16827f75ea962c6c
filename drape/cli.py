"""The ``drape`` command.  Each subcommand lives in the part of the data flow it belongs to and is
imported only when called, so ``drape serve`` never imports torch.

A subcommand module exposes ``add_arguments(parser)`` and ``run(args) -> int``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: name -> (module, one-line help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "template": ("models.cli_template", "build the Anny body template (.npz)"),
    "synth": ("models.synth", "simulate loose garments on moving Anny bodies (ReSynth format)"),
    "cutmap": ("models.cutmap", "compute clothing-cut maps of a dataset from its scans"),
    "resynth-import": ("models.resynth", "write real ReSynth data (FreeCloth layout) as a drape dataset"),
    "train": ("models.train", "train the hybrid model"),
    "distill": ("models.distill", "teach a narrower generator or pose encoder the outputs of a trained one"),
    "eval": ("models.evaluate", "evaluate a trained run on test frames"),
    "info": ("models.info", "print a preset's parameter count and FLOPs per frame"),
    "export": ("export.onnx_export", "export a trained run to an ONNX model bundle"),
    "export-triton": ("export.triton", "write a Triton model repository from a bundle"),
    "adapt": ("models.adapt", "register a body template of another topology onto the Anny template (adapter .npz)"),
    "serve": ("service.cli", "run the HTTP service"),
    "bench": ("export.bench", "per-frame speed of the model and the service against PyTorch, in one run"),
    "render": ("drape.render", "front/back PNG renders of a point cloud (file, dataset frame or service)"),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="drape", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_) in SUBCOMMANDS.items():
        sub.add_parser(name, help=help_, add_help=False)
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in SUBCOMMANDS:
        parser.print_help()
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    name, rest = argv[0], argv[1:]
    try:
        module = importlib.import_module(SUBCOMMANDS[name][0])
    except ModuleNotFoundError as e:
        extra = "render" if name == "render" else "train"
        print(f"drape {name}: needs {e.name!r}; install the extra: pip install 'drape[{extra}]'", file=sys.stderr)
        return 2
    p = argparse.ArgumentParser(prog=f"drape {name}", description=SUBCOMMANDS[name][1])
    module.add_arguments(p)
    return int(module.run(p.parse_args(rest)) or 0)


if __name__ == "__main__":
    raise SystemExit(main())
