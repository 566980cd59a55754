extends: gambling
method: dt
