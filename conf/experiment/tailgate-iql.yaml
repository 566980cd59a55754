extends: tailgate
method: iql
