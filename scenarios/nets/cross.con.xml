<?xml version="1.0" encoding="UTF-8"?>
<connections>
    <crossing node="C" edges="WC CW"/>
    <crossing node="C" edges="EC CE"/>
    <crossing node="C" edges="SC CS"/>
    <crossing node="C" edges="NC CN"/>
</connections>
