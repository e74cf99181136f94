from sb3_achgn.tune.tuner import main

main()
