<?xml version="1.0"?>
<!--
  armlink: the MAVLink 2 dialect of the armbridge rig.

  It includes the standard common.xml (HEARTBEAT, STATUSTEXT, PARAM_*, COMMAND_LONG, TIMESYNC keep their
  standard meaning) and adds the rig's messages in the id range 44000-44099, which no dialect shipped
  with pymavlink uses (tests/test_dialect.py checks this against every bundled dialect).

  Joint arrays have 6 slots, in this order:
    0 S1 (gamma_s), 1 S2 (beta_s), 2 S3 (alpha_s), 3 E (gamma_e), 4 W (gamma_w), 5 S4 (when actuated).
  Slots 0..4 are the paper's generalized coordinates q in its order, so q = position[:5].

  Sizes are chosen against the link budget (docs/link.md "Link budget", drivers/dialect.py:link_budget):
  at 1 kHz state + transducer (device to host) use 63 % of 2 Mbaud, and at 500 Hz 68 % of 921600 baud.

  The vendored common.xml/standard.xml/minimal.xml in message_definitions/ are the copies shipped with
  pymavlink; drivers/armlink.py is generated from this file by running "python -m drivers.dialect regenerate".
-->
<mavlink>
  <include>message_definitions/common.xml</include>
  <version>3</version>
  <dialect>44</dialect>
  <enums>
    <enum name="ARM_JOINT_FLAGS" bitmask="true">
      <description>Per-joint status bits reported in ARM_JOINT_STATE.flags.</description>
      <entry value="1" name="ARM_JOINT_FLAGS_ENABLED"><description>The joint's regulator is running.</description></entry>
      <entry value="2" name="ARM_JOINT_FLAGS_LIMIT_LOW"><description>At or past the lower position limit (hard stop).</description></entry>
      <entry value="4" name="ARM_JOINT_FLAGS_LIMIT_HIGH"><description>At or past the upper position limit (hard stop).</description></entry>
      <entry value="8" name="ARM_JOINT_FLAGS_TORQUE_SATURATED"><description>Regulator output at its torque limit.</description></entry>
      <entry value="16" name="ARM_JOINT_FLAGS_STALLED"><description>Commanded to move but not moving.</description></entry>
      <entry value="32" name="ARM_JOINT_FLAGS_ENCODER_FAULT"><description>Encoder reading implausible (stuck or jumping).</description></entry>
      <entry value="64" name="ARM_JOINT_FLAGS_WATCHDOG"><description>Set-point watchdog expired: ramping to zero.</description></entry>
      <entry value="128" name="ARM_JOINT_FLAGS_CONTACT"><description>The link this joint moves (or what it holds) touches the environment during the period (e.g. the hand on the table).</description></entry>
    </enum>
    <enum name="ARM_FAULT" bitmask="true">
      <description>Controller fault bits reported in ARM_CONTROLLER_STATUS.fault_flags.</description>
      <entry value="1" name="ARM_FAULT_WATCHDOG"><description>No valid set-point within the watchdog timeout.</description></entry>
      <entry value="2" name="ARM_FAULT_ESTOP"><description>Emergency stop latched.</description></entry>
      <entry value="4" name="ARM_FAULT_FIRMWARE"><description>Internal firmware fault.</description></entry>
      <entry value="8" name="ARM_FAULT_ENCODER"><description>An encoder is faulty.</description></entry>
      <entry value="16" name="ARM_FAULT_STALL"><description>A joint is stalled.</description></entry>
      <entry value="32" name="ARM_FAULT_SETPOINT_REJECTED"><description>A set-point was rejected (non-finite or out of range).</description></entry>
      <entry value="64" name="ARM_FAULT_CONTACT"><description>The arm touched the environment (a joint reported ARM_JOINT_FLAGS_CONTACT).</description></entry>
    </enum>
    <enum name="ARM_CONTROLLER_STATE">
      <description>Motor-controller state, ARM_CONTROLLER_STATUS.state.</description>
      <entry value="0" name="ARM_CONTROLLER_STATE_DISABLED"><description>Regulators off, brakes on.</description></entry>
      <entry value="1" name="ARM_CONTROLLER_STATE_ENABLED"><description>Regulators following set-points.</description></entry>
      <entry value="2" name="ARM_CONTROLLER_STATE_ESTOP"><description>Emergency stop latched; needs disable then enable.</description></entry>
      <entry value="3" name="ARM_CONTROLLER_STATE_FAULT"><description>Fault latched; needs disable then enable.</description></entry>
    </enum>
    <enum name="ARM_HOST_STATE">
      <description>The host daemon's safety state, its HEARTBEAT.custom_mode on every link (base_mode has MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, and MAV_MODE_FLAG_SAFETY_ARMED exactly in ARM_HOST_STATE_ACTIVE).</description>
      <entry value="0" name="ARM_HOST_STATE_DISCONNECTED"><description>The controller or the transducer board is not heard, or not confirmed disabled; zero set-points.</description></entry>
      <entry value="1" name="ARM_HOST_STATE_DISARMED"><description>Ready; zero set-points until the operator or the patient arms.</description></entry>
      <entry value="2" name="ARM_HOST_STATE_ACTIVE"><description>Armed: the patient's signals drive the arm.</description></entry>
      <entry value="3" name="ARM_HOST_STATE_FAULT"><description>Faulted; zero set-points until a new, explicit arm.</description></entry>
    </enum>
    <enum name="ARM_BUTTONS" bitmask="true">
      <description>Transducer board buttons, ARM_TRANSDUCER.buttons.</description>
      <entry value="1" name="ARM_BUTTONS_ARM"><description>Arm request (held).</description></entry>
      <entry value="2" name="ARM_BUTTONS_STOP"><description>Patient stop (disarms).</description></entry>
    </enum>
    <enum name="ARM_SELECTOR">
      <description>The patient's movement-type selector, ARM_TRANSDUCER.selector.</description>
      <entry value="0" name="ARM_SELECTOR_STOP"><description>No movement.</description></entry>
      <entry value="1" name="ARM_SELECTOR_TANGENTIAL"><description>Tangential coordination (C0 + C1 with live phi, theta).</description></entry>
      <entry value="2" name="ARM_SELECTOR_TRANSLATORY"><description>Translatory coordination (C1 fed with memorised phi, theta).</description></entry>
      <entry value="3" name="ARM_SELECTOR_FIXED_HAND"><description>Hand fixed to the arm (C0 only, alpha_s and gamma_w held).</description></entry>
    </enum>
    <enum name="MAV_CMD">
      <entry value="44100" name="MAV_CMD_ARM_ESTOP" hasLocation="false" isDestination="false">
        <description>Emergency stop of the motor controller: torque off immediately, latched until disabled.</description>
        <param index="1" label="Reserved">Reserved (0).</param>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="44000" name="ARM_JOINT_STATE">
      <description>Joint state from the motor controller, one frame per regulator stream period.</description>
      <field type="uint64_t" name="time_usec" units="us">Device time of the encoder sample.</field>
      <field type="uint64_t" name="setpoint_time_usec" units="us">Host time (ARM_SETPOINT.time_usec) of the set-point last applied; 0 if none.</field>
      <field type="int32_t[6]" name="position">Encoder counts per joint slot (host applies counts/rev, gear ratio, sign, zero offset).</field>
      <field type="float[6]" name="velocity">Encoder velocity per joint slot, counts/s.</field>
      <field type="uint32_t" name="seq">Sequence number of this state frame.</field>
      <field type="uint32_t" name="setpoint_seq">ARM_SETPOINT.seq of the set-point last applied.</field>
      <field type="uint8_t[6]" name="flags" enum="ARM_JOINT_FLAGS" display="bitmask">Per-joint status bits.</field>
    </message>
    <message id="44001" name="ARM_SETPOINT">
      <description>Joint velocity set-points from the host, one per joint-state frame it answers.</description>
      <field type="uint64_t" name="time_usec" units="us">Host time when sent.</field>
      <field type="uint64_t" name="state_time_usec" units="us">ARM_JOINT_STATE.time_usec of the state this answers.</field>
      <field type="float[6]" name="velocity" units="rad/s">Joint velocity set-point per joint slot.</field>
      <field type="uint32_t" name="seq">Sequence number of this set-point.</field>
      <field type="uint32_t" name="state_seq">ARM_JOINT_STATE.seq of the state this answers.</field>
      <field type="uint8_t" name="target_system">System ID of the motor controller.</field>
      <field type="uint8_t" name="target_component">Component ID of the motor controller.</field>
    </message>
    <message id="44002" name="ARM_TRANSDUCER">
      <description>Raw sample of the patient's transducer board.</description>
      <field type="uint64_t" name="time_usec" units="us">Device time of the sample.</field>
      <field type="uint16_t[4]" name="channels">Raw ADC counts of the transducer channels (0..65535).</field>
      <field type="uint32_t" name="seq">Sequence number of this sample.</field>
      <field type="uint16_t" name="buttons" enum="ARM_BUTTONS" display="bitmask">Buttons held.</field>
      <field type="uint8_t" name="selector" enum="ARM_SELECTOR">Position of the movement-type selector.</field>
    </message>
    <message id="44003" name="ARM_CONTROLLER_STATUS">
      <description>Motor-controller status and faults, at a low rate and on every change.</description>
      <field type="uint64_t" name="time_usec" units="us">Device time.</field>
      <field type="uint32_t" name="fault_flags" enum="ARM_FAULT" display="bitmask">Latched faults.</field>
      <field type="uint32_t" name="rejected_setpoints">Set-points rejected since boot (non-finite, out of range, unsigned).</field>
      <field type="uint32_t" name="watchdog_trips">Watchdog expiries since boot.</field>
      <field type="uint8_t" name="state" enum="ARM_CONTROLLER_STATE">Controller state.</field>
      <field type="uint8_t[6]" name="joint_flags" enum="ARM_JOINT_FLAGS" display="bitmask">Per-joint status bits.</field>
    </message>
  </messages>
</mavlink>
