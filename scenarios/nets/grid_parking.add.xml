<?xml version="1.0" encoding="UTF-8"?>
<!-- A surface car park inside the south-west block of the urban grid (network coordinates). -->
<additional>
    <poly id="carpark0" type="parking" color="0.5,0.5,0.5" fill="1" layer="0" shape="115,115 165,115 165,150 115,150"/>
</additional>
