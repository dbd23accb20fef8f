"""Evaluation: pose errors (`pose_errors`), BOP19 CSV (`bop_results`), BOP22 COCO JSON
(`coco_results`), COCO AP with BOP22 ignore rules (`detection_ap`), dataset-level reports
(`evaluate`) and the instrument-level answers per frame set (`answers`)."""
