<?xml version="1.0" encoding="UTF-8"?>
<!-- Nodes of the Revisor traffic-flow network (paper Table I). Metres, x east, y north. -->
<nodes>
    <node id="n0" x="0.0" y="0.0" type="priority"/>           <!-- ego start, west end of the straight -->
    <node id="n1" x="300.0" y="0.0" type="priority"/>         <!-- start of the curve -->
    <node id="n2" x="450.0" y="150.0" type="priority"/>       <!-- end of the curve, on-ramp joins here -->
    <node id="nr" x="560.0" y="40.0" type="priority"/>        <!-- on-ramp entry -->
    <node id="n3" x="450.0" y="300.0" type="priority"/>       <!-- end of the acceleration lane -->
    <node id="n4" x="450.0" y="450.0" type="priority"/>       <!-- intersection with the cross street -->
    <node id="n5" x="450.0" y="650.0" type="priority"/>       <!-- ego goal -->
    <node id="nW" x="300.0" y="450.0" type="priority"/>       <!-- cross street, west end -->
    <node id="nE" x="600.0" y="450.0" type="priority"/>       <!-- cross street, east end -->
</nodes>
