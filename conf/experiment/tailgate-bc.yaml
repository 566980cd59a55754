extends: tailgate
method: bc
