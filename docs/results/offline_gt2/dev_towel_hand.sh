# Development seeds 730000-730005 (never in a dataset): C4 hand on the towel arm, recorded and replayed
# with the Table 1 PATCH checkpoint. CKPT=OUT/models/patch_effnet.pt DEV=out/dev bash dev_towel_hand.sh
set -e
mkdir -p "${DEV:-out/dev_towel_hand}"
for s in 730000 730001 730002 730003 730004 730005; do
  f="${DEV:-out/dev_towel_hand}"/C4_hand_right_$s.mcap
  patchmon sim record --out $f --scenario C4 --target-arm right --variant hand --seed $s --force > /dev/null 2>&1
  patchmon replay $f --out "${DEV:-out/dev_towel_hand}"/r$s.csv --ckpt "${CKPT:?set CKPT to OUT/models/patch_effnet.pt of the bench run}" --arm right --threads 2 --force 2>&1 | grep "^right"
done
