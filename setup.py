"""Package discovery only (the metadata lives in pyproject.toml).

The shipped inference weights (``weights/`` at the repository root, a fixed place in the
layout) go into wheels as the data-only package ``imagine_weights``, so a plain
``pip install .`` serves with them; ``perception.weights_dir`` finds them there. Training
states (``weights/checkpoints``) stay out.
"""

from setuptools import find_packages, setup

setup(
    packages=[*find_packages(include=["perception*", "planning*", "service*"]), "imagine_weights"],
    package_dir={"imagine_weights": "weights"},
    package_data={
        "": ["*.json", "*.png", "*.npz", "*.bin", "*.label", "*.txt", "*.md"],
        "imagine_weights": ["*.pt", "*.json", "*.md"],
    },
    exclude_package_data={"imagine_weights": ["checkpoints/*"]},
)
