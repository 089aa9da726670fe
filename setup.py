"""Packaging for kukapick.

The repository keeps its subpackages as top-level folders (``envs/``, ``agents/``, ...), but they are
installed under the single ``kukapick`` namespace (``kukapick.envs``, ``kukapick.agents``, ...):
PyPI already owns the generic names, so nothing generic may land at the top of site-packages.
``core/`` holds the package root itself (``kukapick/__init__.py`` and the CLI); it is not called
``kukapick/`` so that a ``python`` started in the repository root cannot shadow the installed package
with a half-populated folder of the same name.
"""

from setuptools import setup

SUBPACKAGES = ("envs", "agents", "agents.hyperparams", "detection", "mapping", "sanet")

setup(
    name="kukapick",
    version="0.1.0",
    description="Learning robotic pick-and-place in PyBullet: Kuka iiwa, Faster R-CNN, DQN, SA-Net",
    long_description=open("README.md", encoding="utf-8").read(),
    long_description_content_type="text/markdown",
    license="MIT",
    python_requires=">=3.10,<3.13",
    packages=["kukapick"] + [f"kukapick.{name}" for name in SUBPACKAGES],
    package_dir={"kukapick": "core", **{f"kukapick.{name}": name.replace(".", "/") for name in SUBPACKAGES}},
    package_data={"kukapick.agents.hyperparams": ["*.yml"]},
    install_requires=[
        "numpy>=1.26,<3",
        "pybullet>=3.2.6,<3.3",
        "gymnasium>=1.0,<1.3",
        "stable-baselines3>=2.7,<3",  # LinearSchedule (train_dqn.keep_exploration_steps)
        "torch>=2.4,<=2.14.1",
        "torchvision>=0.19,<=0.29.1",
        "opencv-python-headless>=4.8,<5",
        "matplotlib>=3.8,<4",
        "tqdm>=4.66,<5",
        "pyyaml>=6,<7",
        "tensorboard>=2.15,<3",
        "rich>=13,<16",
        "imageio>=2.30,<3",
        "defusedxml>=0.7,<1",
        "torchmetrics>=1.4,<2",
        "faster-coco-eval>=1.6,<2",
        "scikit-learn>=1.4,<2",
        "filelock>=3.12,<5",
    ],
    extras_require={
        # detecto itself is installed by ./run with --no-deps (its opencv-python would shadow the
        # headless build); pandas is the one dependency of it that we lack.
        # The notebook packages are in dev because the test suite executes every notebook.
        "dev": ["pytest>=8,<10", "pytest-timeout>=2.3", "rl_zoo3>=2.4,<3", "pandas>=2",
                "nbclient>=0.10", "ipykernel>=6.29", "nbformat>=5.10"],
        "bench": ["panda-gym>=3.0.7,<3.1", "gym==0.26.2"],
        "notebooks": ["nbclient>=0.10", "ipykernel>=6.29", "nbformat>=5.10"],
    },
    entry_points={"console_scripts": ["kukapick = kukapick.cli:main"]},
    classifiers=[
        "Programming Language :: Python :: 3.11",
        "Topic :: Scientific/Engineering :: Artificial Intelligence",
    ],
)
