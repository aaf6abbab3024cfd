<?xml version="1.0" encoding="UTF-8"?>
<!-- Lane connections. m2 lane 0 is the acceleration lane of the on-ramp: it has no successor, so ramp
     traffic must merge left before n3. -->
<connections>
    <connection from="s1" to="c1" fromLane="0" toLane="0"/>
    <connection from="s1" to="c1" fromLane="1" toLane="1"/>
    <connection from="s1" to="c1" fromLane="2" toLane="2"/>
    <connection from="c1" to="m2" fromLane="0" toLane="1"/>
    <connection from="c1" to="m2" fromLane="1" toLane="2"/>
    <connection from="c1" to="m2" fromLane="2" toLane="3"/>
    <connection from="r1" to="m2" fromLane="0" toLane="0"/>
    <connection from="m2" to="m3" fromLane="1" toLane="0"/>
    <connection from="m2" to="m3" fromLane="2" toLane="1"/>
    <connection from="m2" to="m3" fromLane="3" toLane="2"/>
    <connection from="m3" to="m4" fromLane="0" toLane="0"/>
    <connection from="m3" to="m4" fromLane="1" toLane="1"/>
    <connection from="m3" to="m4" fromLane="2" toLane="2"/>
    <connection from="m3" to="xEout" fromLane="0" toLane="0"/>
    <connection from="xWin" to="xEout" fromLane="0" toLane="0"/>
    <connection from="xWin" to="m4" fromLane="0" toLane="2"/>
    <connection from="xEin" to="xWout" fromLane="0" toLane="0"/>
    <connection from="xEin" to="m4" fromLane="0" toLane="0"/>
</connections>
