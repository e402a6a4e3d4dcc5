"""Packaging beyond what pyproject.toml can say: ``models/`` ships inside the wheel as the
``deepsim_models`` package (its ONNX graphs and cards as package data), so ``pip install .``
carries the models and ``service.inference.registry`` finds them outside the source tree; the
web page's static files ride along as package data of ``service.api``."""

from setuptools import find_packages, setup

setup(
    # the web page's folder is data, named as a package so that setuptools ships it without
    # warning about an importable folder it was not told of
    packages=[*find_packages(include=["service*", "training*"]), "service.api.ui", "deepsim_models"],
    package_dir={"deepsim_models": "models"},
    package_data={"deepsim_models": ["*.onnx", "*.card.json"], "service.api.ui": ["*.html", "*.js", "*.css"]},
)
