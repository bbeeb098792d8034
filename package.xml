<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>stage_control</name>
  <version>0.1.0</version>
  <description>
    Setpoint control of high-precision motion stages with friction: simulated plants with
    set-valued friction (Moreau time-stepping), quantised encoders, PID / reset PID /
    PD-to-PID switching / damped reset controllers, an action-like setpoint service,
    rosbag2 recording and settling analysis.
  </description>
  <maintainer email="stage-control@example.org">stage_control maintainers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>builtin_interfaces</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-rosbags-pip</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <!-- the one compiled closed-loop kernel -->
  <exec_depend>python3-numba</exec_depend>
  <!-- the plots of stage-demo, stage-analyze plot and the design tools -->
  <exec_depend>python3-matplotlib</exec_depend>
  <!-- the launch file (share/stage_control/launch/stage.launch.py) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <!-- dask and distributed (stage-montecarlo on a cluster, optional) have no rosdep key:
       pip install dask distributed (versions in requirements.txt) -->
  <!-- cvxpy (as cvxpy-base) and clarabel (the LMI conditions of stage-stability) have no rosdep key either:
       pip install cvxpy-base clarabel (versions in requirements.txt) -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
