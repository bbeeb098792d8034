<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of the node processes the tests start (test/ros_helpers.py ros_env).
     Node processes started in the same instant can stay undiscovered until the next
     participant announcement, 3 s by default; every 0.3 s here, so a bring-up is seen in
     about 1 s instead of 4 s.  Fast DDS's own log lines go to stderr instead of stdout
     (StdoutErrConsumer): the tests read the console scripts' stdout (JSON, stage-move's lines),
     and a shared-memory port that a killed process left locked in /dev/shm makes Fast DDS print
     "[RTPS_TRANSPORT_SHM Error] Failed init_port ..." there.  Nothing else differs from the
     middleware's defaults. -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <log>
    <use_default>FALSE</use_default>
    <consumer><class>StdoutErrConsumer</class></consumer>
  </log>
  <profiles>
    <participant profile_name="stage_control_tests" is_default_profile="true">
      <rtps>
        <builtin>
          <discovery_config>
            <leaseAnnouncement><sec>0</sec><nanosec>300000000</nanosec></leaseAnnouncement>
          </discovery_config>
        </builtin>
      </rtps>
    </participant>
  </profiles>
</dds>
