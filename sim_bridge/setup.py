from setuptools import setup

PACKAGE = "sim_bridge"

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=[PACKAGE],
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    description="MuJoCo bridge node for closed-loop evaluation over ROS 2 topics",
    license="Apache-2.0",
    entry_points={"console_scripts": ["sim_bridge = sim_bridge.bridge_node:main"]},
)
