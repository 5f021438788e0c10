from glob import glob

from setuptools import find_packages, setup

package_name = "cartpend_bringup"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/config", sorted(glob("config/*.yaml"))),
        ("share/" + package_name + "/rviz", sorted(glob("rviz/*.rviz"))),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="cartpend dev",
    maintainer_email="dev@cartpend.invalid",
    description="System configurations (presets) and the cartpend command line.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "cartpend = cartpend_bringup.cli:main",
        ],
    },
)
