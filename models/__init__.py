"""PyTorch side of drape (training, evaluation, data); ``service/`` never imports it."""

from pathlib import Path

#: the committed Anny template (``drape template`` rebuilds it)
DEFAULT_TEMPLATE = Path(__file__).resolve().parent / "assets" / "anny_default.npz"
