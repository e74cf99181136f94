from sb3_achgn.dyna.quickstart import main

main()
