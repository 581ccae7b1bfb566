from posegraphd.cli import main

main()
