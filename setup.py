"""ament_python package setup for blind_planner (installed the way colcon does)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "blind_planner"

NODES = {
    "quadrotor_sim": "blind_planner.nodes.quadrotor_sim:main",
    "observation_gate": "blind_planner.nodes.observation_gate:main",
    "identification": "blind_planner.nodes.identification:main",
    "ssp_planner": "blind_planner.nodes.ssp_planner:main",
    "controller": "blind_planner.nodes.controller:main",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", sorted(glob("config/*.yaml"))),
        (f"share/{PACKAGE}/models", sorted(glob("models/*"))),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="blind_planner maintainers",
    maintainer_email="blind-planner@example.com",
    description="Risk-aware planning and control under unknown dynamics with hybrid observations",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [f"{name} = {target}" for name, target in NODES.items()]
        + ["blind-planner = blind_planner.cli:main"],
    },
)
