extends: gambling
method: d2t2
