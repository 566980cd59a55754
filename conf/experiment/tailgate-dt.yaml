extends: tailgate
method: dt
