<?xml version="1.0" encoding="UTF-8"?>
<!-- A two-lane rural road (one lane per direction): 400 m straight, a 90 degree left bend of
     radius 100 m, 400 m straight. Something standing just past the bend is seen late. -->
<nodes>
    <node id="A" x="0" y="0" type="priority"/>
    <node id="B" x="400" y="0" type="priority"/>
    <node id="C" x="500" y="100" type="priority"/>
    <node id="D" x="500" y="500" type="priority"/>
</nodes>
