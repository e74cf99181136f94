from sb3_achgn.tune.cli import main

main()
