from sb3_achgn.data.preview import main

main()
