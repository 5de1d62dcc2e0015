<?xml version="1.0"?>
<mavlink>
  <!--
    mavroute dialect: attack-resilient routing for UAV swarms (MAVLink 2 only).

    The source of truth is the table in shared/DESIGN.md. Fields are written in exactly
    the order of that table: the CRC extra byte is computed from the names and types in
    wire order, so reordering or renaming a field breaks every peer that implements it.
    Message ids 61500-61505 lie clear of every allocated range. Fields after <extensions/>
    (ROUTE_NEXT_HOP's extra next hops and weights) are MAVLink 2 extensions: not in the CRC
    extra, and a receiver built without them still decodes the message (docs/PROTOCOL.md).

    We include standard.xml rather than common.xml. standard.xml (with minimal.xml) carries
    the two telemetry messages the service reads, HEARTBEAT (0) and GLOBAL_POSITION_INT (33),
    with the same CRC extras as common.xml, and keeps the generated Python module near
    100 KB instead of the 1.8 MB that common.xml produces. Other telemetry in a log
    (ATTITUDE, SYS_STATUS, ...) is then an unknown message to us, which is what we want.

    All ids in this dialect are MAVLink sysids. target_* names the receiver, as in common.xml.
  -->
  <include>standard.xml</include>
  <enums>
    <enum name="MAVROUTE_ROUTE_FLAGS" bitmask="true">
      <description>Bits of ROUTE_NEXT_HOP.flags.</description>
      <entry value="1" name="MAVROUTE_ROUTE_FLAGS_RECOVERED">
        <description>The route changed because of an attack (a recovered route).</description>
      </entry>
      <entry value="2" name="MAVROUTE_ROUTE_FLAGS_UNREACHABLE">
        <description>No route exists from target_system to destination; next_hop is 0.</description>
      </entry>
    </enum>
    <enum name="MAVROUTE_ATTACK_STATE">
      <description>State carried by ROUTE_ATTACK_NOTICE.state.</description>
      <entry value="0" name="MAVROUTE_ATTACK_STATE_RESTORED">
        <description>The system is restored and may rejoin the graph.</description>
      </entry>
      <entry value="1" name="MAVROUTE_ATTACK_STATE_ATTACKED">
        <description>The system is attacked or destroyed and must leave the graph.</description>
      </entry>
    </enum>
    <enum name="MAVROUTE_ACK_RESULT">
      <description>Result carried by ROUTE_ATTACK_ACK.result.</description>
      <entry value="0" name="MAVROUTE_ACK_RESULT_ACCEPTED">
        <description>The notice was accepted and applied.</description>
      </entry>
      <entry value="1" name="MAVROUTE_ACK_RESULT_DUPLICATE">
        <description>The notice repeats one already applied (same sender and seq).</description>
      </entry>
      <entry value="2" name="MAVROUTE_ACK_RESULT_REJECTED">
        <description>The notice was rejected: unsigned or bad signature while signing is required.</description>
      </entry>
      <entry value="3" name="MAVROUTE_ACK_RESULT_UNKNOWN_SYSTEM">
        <description>attacked_system is not a system the service knows.</description>
      </entry>
    </enum>
    <enum name="MAVROUTE_FLOW_ACTION">
      <description>Action carried by ROUTE_FLOW.action.</description>
      <entry value="0" name="MAVROUTE_FLOW_ACTION_REMOVE">
        <description>Stop routing the flow from source to destination.</description>
      </entry>
      <entry value="1" name="MAVROUTE_FLOW_ACTION_ADD">
        <description>Start routing the flow from source to destination.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="61500" name="ROUTE_NEXT_HOP">
      <description>Service to UAV: the next hop that target_system uses to reach destination.</description>
      <field type="uint64_t" name="time_usec" units="us">Time the route was computed (UNIX epoch).</field>
      <field type="uint32_t" name="route_version">Route table version; grows on every recompute. Receivers drop older versions.</field>
      <field type="uint32_t" name="est_delay_us" units="us">Estimated remaining delay from target_system to destination.</field>
      <field type="uint8_t" name="target_system">System that applies this route (the receiver).</field>
      <field type="uint8_t" name="target_component">Component that applies this route; 0 for all.</field>
      <field type="uint8_t" name="destination">Destination sysid of the flow.</field>
      <field type="uint8_t" name="next_hop">Sysid to forward to; 0 when there is no route.</field>
      <field type="uint8_t" name="hops_to_go">Hops remaining from target_system to destination.</field>
      <field type="uint8_t" name="flags" enum="MAVROUTE_ROUTE_FLAGS" display="bitmask">Route flags: bit 0 RECOVERED (changed because of an attack), bit 1 UNREACHABLE.</field>
      <extensions/>
      <field type="uint8_t" name="next_hop_weight">Share of the traffic to destination that target_system sends to next_hop, in 255ths. All weights 0 (a sender without multipath): all of it goes to next_hop.</field>
      <field type="uint8_t" name="next_hop_2">A second next hop, strictly closer to destination in the service's cost (the next hops never loop); 0 for none.</field>
      <field type="uint8_t" name="next_hop_2_weight">Share of the traffic to destination sent to next_hop_2, in 255ths; 0 when next_hop_2 is 0.</field>
      <field type="uint8_t" name="next_hop_3">A third next hop, like next_hop_2; 0 for none (always 0 when next_hop_2 is).</field>
      <field type="uint8_t" name="next_hop_3_weight">Share of the traffic to destination sent to next_hop_3, in 255ths; 0 when next_hop_3 is 0.</field>
    </message>
    <message id="61501" name="ROUTE_ATTACK_NOTICE">
      <description>Detector or GCS to service: a system was attacked (destroyed) or restored. Must be signed when the service has a signing key.</description>
      <field type="uint64_t" name="time_usec" units="us">Time of detection (UNIX epoch).</field>
      <field type="uint16_t" name="seq">Notice sequence number of the sender, echoed by ROUTE_ATTACK_ACK.</field>
      <field type="uint8_t" name="attacked_system">Sysid of the attacked or restored system.</field>
      <field type="uint8_t" name="state" enum="MAVROUTE_ATTACK_STATE">1 attacked/destroyed, 0 restored.</field>
    </message>
    <message id="61502" name="ROUTE_ATTACK_ACK">
      <description>Service to notice sender: the outcome of a ROUTE_ATTACK_NOTICE.</description>
      <field type="uint16_t" name="seq">seq of the acknowledged notice.</field>
      <field type="uint8_t" name="attacked_system">attacked_system of the acknowledged notice.</field>
      <field type="uint8_t" name="result" enum="MAVROUTE_ACK_RESULT">0 accepted, 1 duplicate, 2 rejected (unsigned or bad signature), 3 unknown system.</field>
    </message>
    <message id="61503" name="ROUTE_FLOW">
      <description>Any to service: add or remove a flow to route. Must be signed when the service has a signing key.</description>
      <field type="uint8_t" name="source">Source sysid of the flow.</field>
      <field type="uint8_t" name="destination">Destination sysid of the flow.</field>
      <field type="uint8_t" name="action" enum="MAVROUTE_FLOW_ACTION">1 add, 0 remove.</field>
    </message>
    <message id="61504" name="QUEUE_STATUS">
      <description>UAV to service: the sender's forwarding queue (eta and l_p of the paper's delay model).</description>
      <field type="uint16_t" name="queued_packets">Packets waiting in the sender's queue (eta).</field>
      <field type="uint16_t" name="packet_bytes" units="bytes">Packet length used by the sender (l_p).</field>
      <extensions/>
      <field type="uint32_t" name="queued_work_us" units="us">Airtime of the packets now queued at the sender, each at the rate of the hop it will take (its unfinished work); 0 with queued_packets above 0: not given.</field>
    </message>
    <message id="61505" name="ROUTE_HOP_REPORT">
      <description>UAV to service: the measured delay of one packet this UAV forwarded over one hop (the paper's T_ij, measured).</description>
      <field type="uint64_t" name="time_usec" units="us">Time the measurement was taken (UNIX epoch).</field>
      <field type="uint32_t" name="delay_us" units="us">Measured delay of a packet this UAV forwarded: from its enqueue here to its receipt at next_hop; 0 when lost.</field>
      <field type="uint8_t" name="destination">Destination sysid of the forwarded packet.</field>
      <field type="uint8_t" name="next_hop">Sysid of the hop the packet took.</field>
      <field type="uint8_t" name="lost">1 when the packet was lost on that hop (delay_us is then 0), else 0.</field>
    </message>
  </messages>
</mavlink>
