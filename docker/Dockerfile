# cartpend on a real ROS 2 Jazzy (apt) image: the same ros2_ws as `make setup`, built with colcon.
# Build from the repository root:   docker build -f docker/Dockerfile -t cartpend .
# Run the demo (default command):   docker run --rm -v "$PWD/out:/cartpend/out" cartpend
# See docker/README.md for `ros2 run`, `ros2 topic echo` and `ros2 bag record` against it.
FROM ros:jazzy

SHELL ["/bin/bash", "-o", "pipefail", "-c"]
ENV DEBIAN_FRONTEND=noninteractive \
    ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
    PIP_BREAK_SYSTEM_PACKAGES=1 \
    PIP_NO_CACHE_DIR=1

WORKDIR /cartpend
# Only the package manifests first, so that the dependency layers are cached across source edits.
COPY ros2_ws/src/cartpend_msgs/package.xml ros2_ws/src/cartpend_msgs/package.xml
COPY ros2_ws/src/cartpend_ros/package.xml ros2_ws/src/cartpend_ros/package.xml
COPY ros2_ws/src/cartpend_sim/package.xml ros2_ws/src/cartpend_sim/package.xml
COPY ros2_ws/src/cartpend_control/package.xml ros2_ws/src/cartpend_control/package.xml
COPY ros2_ws/src/cartpend_bringup/package.xml ros2_ws/src/cartpend_bringup/package.xml

# apt, through rosdep, for everything apt has (numpy, scipy, yaml, matplotlib, the ROS messages ...).
# The keys rosdep cannot resolve on Ubuntu 24.04 are skipped here and pip-installed below.
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3-pip ros-jazzy-rosbag2-storage-mcap \
 && rosdep update --rosdistro jazzy \
 && rosdep install --from-paths ros2_ws/src --ignore-src -y --rosdistro jazzy \
      --skip-keys "python3-casadi python3-control python3-rosbags python3-mujoco python3-numba python3-dask python3-distributed python3-tqdm" \
 && rm -rf /var/lib/apt/lists/*

# pip only for what apt lacks (versions as in requirements.txt).
RUN python3 -m pip install casadi==3.8.2 control==0.10.2 rosbags==0.11.9 mujoco==4.0.1 numba==0.68.1 \
      dask==2026.11.0 distributed==2026.11.0 tqdm==4.70.2

COPY ros2_ws/src ros2_ws/src
RUN . /opt/ros/jazzy/setup.bash \
 && cd ros2_ws \
 && colcon build --event-handlers console_cohesion+

# Every shell of the image sees the workspace (ros2 run cartpend_sim simulator, ros2 topic echo, ...).
RUN echo 'source /opt/ros/jazzy/setup.bash && source /cartpend/ros2_ws/install/setup.bash' >> /etc/bash.bashrc
COPY docker/entrypoint.sh /entrypoint.sh
ENTRYPOINT ["/entrypoint.sh"]
WORKDIR /cartpend/out
CMD ["cartpend", "demo", "-o", "/cartpend/out/demo"]
