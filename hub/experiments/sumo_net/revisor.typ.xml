<?xml version="1.0" encoding="UTF-8"?>
<!-- Edge types. speed in m/s; the arterial has priority over the ramp and the cross street. -->
<types>
    <type id="arterial" numLanes="3" speed="16.67" priority="3" width="3.5"/>
    <type id="ramp" numLanes="1" speed="13.89" priority="2" width="3.5"/>
    <type id="cross" numLanes="1" speed="13.89" priority="1" width="3.5"/>
</types>
