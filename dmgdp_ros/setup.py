from glob import glob

from setuptools import setup

PACKAGE = "dmgdp_ros"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=[PACKAGE],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.xml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.launch.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    description="ROS 2 node serving an exported DMGDP policy",
    license="Apache-2.0",
    entry_points={"console_scripts": ["policy_node = dmgdp_ros.policy_node:main"]},
)
