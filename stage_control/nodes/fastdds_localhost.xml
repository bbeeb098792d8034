<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile of the stage's processes when discovery is localhost-only
     (stage_control/nodes/node_health.py, msg_docs/security.md).  Every socket is bound to
     127.0.0.1: the UDP transport may use the loopback interface only, shared memory serves
     processes on this host, and discovery asks the first 32 participant ports on 127.0.0.1
     (as rmw_fastrtps' own LOCALHOST range does, but without the extra UDP transport that
     range adds, whose sockets are bound to 0.0.0.0 and to the host's external address).
     Fast DDS's own log lines go to stderr (StdoutErrConsumer), never into what a node
     process prints on stdout (the bring-up's lines). -->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <log>
    <use_default>FALSE</use_default>
    <consumer><class>StdoutErrConsumer</class></consumer>
  </log>
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>stage_loopback_udp</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList><address>127.0.0.1</address></interfaceWhiteList>
        <maxInitialPeersRange>32</maxInitialPeersRange>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>stage_shm</transport_id>
        <type>SHM</type>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="stage_control_localhost" is_default_profile="true">
      <rtps>
        <builtin>
          <initialPeersList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </initialPeersList>
        </builtin>
        <userTransports>
          <transport_id>stage_shm</transport_id>
          <transport_id>stage_loopback_udp</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
