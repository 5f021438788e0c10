from setuptools import find_packages, setup

package_name = "cartpend_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="cartpend dev",
    maintainer_email="dev@cartpend.invalid",
    description="The ROS glue both cartpend nodes share.",
    license="Apache-2.0",
)
