"""ament_python package `affordance` (Python module `affordance_ros`)."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "affordance"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(include=["affordance_ros", "affordance_ros.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="affordance maintainers",
    maintainer_email="maintainers@affordance-ros.org",
    description="Human-aligned grasp affordance heatmaps from DINOv2 and pairwise preferences",
    license="MIT",
    python_requires=">=3.10",
    entry_points={
        "console_scripts": [
            "affordance = affordance_ros.cli:main",
        ],
    },
)
