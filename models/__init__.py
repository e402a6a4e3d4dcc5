"""The shipped models: ``<name>.card.json`` and the ONNX graphs it names (with their SHA-256).

Installed as the ``deepsim_models`` package; ``service.inference.registry`` reads this folder.
"""

from pathlib import Path

DIR = Path(__file__).resolve().parent
