<?xml version="1.0"?>
<!--
  Control laws of the ccw-trail project, run natively by JSBSim every simulation frame.

  Loaded into each F-16 (lead and chase) as a <system>, so that it runs before the F-16's own
  fly-by-wire laws. Python sets targets at the agent rate; the loops below track them at the
  simulation rate, in C++.

  Channels run only while their `execute` property is non-zero, so that an aircraft pays only
  for the laws it uses:
    ap/engaged      load-factor and roll-rate loops (off during trim), tracking
                    ap/nz-target-set (g) and ap/p-target-set-rps (rad/s): the chase's targets.
    ap/mode         attitude hold (the lead): ap/phi-target-rad and ap/gamma-target-rad become
                    the load-factor and roll-rate targets above.
    ap/autothrottle holds ap/vt-target-fps around ap/throttle-base; off, the throttle stays
                    where Python set it.
  ap/reset-integrators > 0 zeroes every integrator (JSBSim's own reset leaves them).
  Integrators hold while their output is saturated in the direction of the error (anti-windup).
-->
<system name="ccw-autopilot">

  <property value="0">ap/engaged</property>
  <property value="0">ap/reset-integrators</property>
  <property value="0">ap/mode</property>
  <property value="1">ap/nz-target-set</property>
  <property value="0">ap/p-target-set-rps</property>
  <property value="0">ap/phi-target-rad</property>
  <property value="0">ap/gamma-target-rad</property>
  <property value="600">ap/vt-target-fps</property>
  <property value="0">ap/autothrottle</property>
  <property value="0.34">ap/throttle-base</property>

  <!-- Gains and limits: set from Python (aircraft.f16.ControlGains) at construction. -->
  <property value="2.0">ap/k-phi</property>
  <property value="1.6">ap/p-max-rps</property>
  <property value="0.5">ap/k-gamma</property>
  <property value="-2.0">ap/nz-min</property>
  <property value="7.0">ap/nz-max</property>
  <property value="0.12">ap/k-nz</property>
  <property value="0.6">ap/ki-nz</property>
  <property value="0.2">ap/ff-nz</property>
  <property value="0.3">ap/k-p</property>
  <property value="0.5">ap/ki-p</property>
  <property value="0.3979">ap/ff-p</property>
  <property value="0.02">ap/k-vt</property>
  <property value="0.002">ap/ki-vt</property>
  <property value="0.0">ap/throttle-min</property>
  <property value="0.5">ap/throttle-max</property>

  <channel name="ccw-attitude-hold" execute="ap/mode">
    <!-- Bank hold: roll-rate target proportional to the bank error, saturated. -->
    <fcs_function name="ap/p-attitude-rps">
      <function>
        <product>
          <property>ap/k-phi</property>
          <difference>
            <property>ap/phi-target-rad</property>
            <property>attitude/phi-rad</property>
          </difference>
        </product>
      </function>
      <clipto><min>-ap/p-max-rps</min><max>ap/p-max-rps</max></clipto>
      <output>ap/p-target-set-rps</output>
    </fcs_function>

    <!-- Flight-path hold: the load factor of a steady banked path plus a correction
         gamma_dot = k (gamma_t - gamma), each divided by cos(bank) to act vertically. -->
    <fcs_function name="ap/nz-attitude">
      <function>
        <quotient>
          <sum>
            <cos><property>flight-path/gamma-rad</property></cos>
            <product>
              <property>ap/k-gamma</property>
              <difference>
                <property>ap/gamma-target-rad</property>
                <property>flight-path/gamma-rad</property>
              </difference>
              <quotient>
                <property>velocities/vt-fps</property>
                <value>32.174</value>
              </quotient>
            </product>
          </sum>
          <max>
            <cos><property>attitude/phi-rad</property></cos>
            <value>0.3</value>
          </max>
        </quotient>
      </function>
      <output>ap/nz-target-set</output>
    </fcs_function>

  </channel>

  <channel name="ccw-load-factor" execute="ap/engaged">
    <pure_gain name="ap/nz-target">
      <input>ap/nz-target-set</input>
      <gain>1</gain>
      <clipto><min>ap/nz-min</min><max>ap/nz-max</max></clipto>
    </pure_gain>
    <summer name="ap/nz-error">
      <input>ap/nz-target</input>
      <input>-accelerations/Nz</input>
    </summer>
    <!-- Integrator held (trigger non-zero) while the stick is saturated: anti-windup. -->
    <switch name="ap/nz-hold">
      <default value="0"/>
      <test value="-1">ap/reset-integrators gt 0</test>
      <test logic="OR" value="1">
        <test logic="AND">
          fcs/elevator-cmd-norm le -0.999
          ap/nz-error gt 0
        </test>
        <test logic="AND">
          fcs/elevator-cmd-norm ge 0.439
          ap/nz-error lt 0
        </test>
      </test>
    </switch>
    <pid name="ap/nz-pid">
      <trigger>ap/nz-hold</trigger>
      <input>ap/nz-error</input>
      <kp>ap/k-nz</kp>
      <ki>ap/ki-nz</ki>
      <kd>0</kd>
    </pid>
    <fcs_function name="ap/nz-feedforward">
      <function>
        <product>
          <property>ap/ff-nz</property>
          <difference>
            <property>ap/nz-target</property>
            <value>1</value>
          </difference>
        </product>
      </function>
    </fcs_function>
    <!-- Negative stick pulls. -->
    <summer name="ap/elevator-cmd">
      <input>-ap/nz-pid</input>
      <input>-ap/nz-feedforward</input>
      <clipto><min>-1</min><max>0.44</max></clipto>
      <output>fcs/elevator-cmd-norm</output>
    </summer>
  </channel>

  <channel name="ccw-roll-rate" execute="ap/engaged">
    <summer name="ap/p-error">
      <input>ap/p-target-set-rps</input>
      <input>-velocities/p-rad_sec</input>
    </summer>
    <switch name="ap/p-hold">
      <default value="0"/>
      <test value="-1">ap/reset-integrators gt 0</test>
      <test logic="OR" value="1">
        <test logic="AND">
          fcs/aileron-cmd-norm le -0.999
          ap/p-error lt 0
        </test>
        <test logic="AND">
          fcs/aileron-cmd-norm ge 0.999
          ap/p-error gt 0
        </test>
      </test>
    </switch>
    <pid name="ap/p-pid">
      <trigger>ap/p-hold</trigger>
      <input>ap/p-error</input>
      <kp>ap/k-p</kp>
      <ki>ap/ki-p</ki>
      <kd>0</kd>
    </pid>
    <fcs_function name="ap/p-feedforward">
      <function>
        <product>
          <property>ap/ff-p</property>
          <property>ap/p-target-set-rps</property>
        </product>
      </function>
    </fcs_function>
    <summer name="ap/aileron-cmd">
      <input>ap/p-pid</input>
      <input>ap/p-feedforward</input>
      <clipto><min>-1</min><max>1</max></clipto>
      <output>fcs/aileron-cmd-norm</output>
    </summer>
  </channel>

  <channel name="ccw-throttle" execute="ap/autothrottle">
    <summer name="ap/vt-error">
      <input>ap/vt-target-fps</input>
      <input>-velocities/vt-fps</input>
    </summer>
    <switch name="ap/vt-hold">
      <default value="0"/>
      <test value="-1">ap/reset-integrators gt 0</test>
      <test logic="OR" value="1">
        <test logic="AND">
          fcs/throttle-cmd-norm le ap/throttle-min
          ap/vt-error lt 0
        </test>
        <test logic="AND">
          fcs/throttle-cmd-norm ge ap/throttle-max
          ap/vt-error gt 0
        </test>
      </test>
    </switch>
    <pid name="ap/vt-pid">
      <trigger>ap/vt-hold</trigger>
      <input>ap/vt-error</input>
      <kp>ap/k-vt</kp>
      <ki>ap/ki-vt</ki>
      <kd>0</kd>
    </pid>
    <summer name="ap/throttle-cmd">
      <input>ap/throttle-base</input>
      <input>ap/vt-pid</input>
      <clipto><min>ap/throttle-min</min><max>ap/throttle-max</max></clipto>
      <output>fcs/throttle-cmd-norm</output>
    </summer>
  </channel>
</system>
