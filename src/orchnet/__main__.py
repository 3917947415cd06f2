from orchnet.cli import main

main()
