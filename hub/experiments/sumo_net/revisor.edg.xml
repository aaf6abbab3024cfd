<?xml version="1.0" encoding="UTF-8"?>
<!-- Edges. Ego route: s1 (straight, 3 lanes) - c1 (left curve, R = 150 m) - m2 (on-ramp merge, 3 lanes +
     acceleration lane) - m3 (3 lanes) - junction n4 (priority, cross street yields) - m4 (3 lanes). -->
<edges>
    <edge id="s1" from="n0" to="n1" type="arterial"/>
    <edge id="c1" from="n1" to="n2" type="arterial"
          shape="300.00,0.00 319.58,1.28 338.82,5.11 357.40,11.42 375.00,20.10 391.31,31.00 406.07,43.93 419.00,58.69 429.90,75.00 438.58,92.60 444.89,111.18 448.72,130.42 450.00,150.00"/>
    <edge id="r1" from="nr" to="n2" type="ramp" shape="560.00,40.00 520.00,70.00 485.00,105.00 462.00,135.00 450.00,150.00"/>
    <edge id="m2" from="n2" to="n3" type="arterial" numLanes="4"/>
    <edge id="m3" from="n3" to="n4" type="arterial"/>
    <edge id="m4" from="n4" to="n5" type="arterial"/>
    <edge id="xWin" from="nW" to="n4" type="cross"/>
    <edge id="xEout" from="n4" to="nE" type="cross"/>
    <edge id="xEin" from="nE" to="n4" type="cross"/>
    <edge id="xWout" from="n4" to="nW" type="cross"/>
</edges>
