extends: tailgate
method: d2t2-n
